"""Small dense SPD linear algebra in plain XLA operations (no LAPACK custom calls).

Batched LAPACK calls (Cholesky, triangular solves) inside ``jax.vmap`` deadlock at random on
the 2-core CPU machines with jaxlib 0.10.2, also in chunks of 16 (measured: a benchmark of
chunked DMPC solves hung, every thread waiting). The DMPC only needs inverses of SPD matrices
of 10-40 rows, once per metric refresh, so they are computed here by the sweep operator
(Gauss-Jordan elimination on the diagonal pivots, Goodnight 1979): n rank-one updates in a
``lax.fori_loop``, each an elementwise operation that vmaps into one batched kernel on any
backend. For an SPD matrix every pivot is positive, so no pivoting is needed; a Tikhonov jitter
(``JITTER`` times the mean diagonal) keeps them away from zero in float32.

An unbatched call (a single solve, or each step of a ``lax.map``) takes LAPACK's Cholesky
instead: one custom call in place of the n steps of the sweep's loop, whose per-step overhead
dominates a lone solve on the CPU (measured in ``jaxdmpc bench solver``). The choice is made by
a :func:`jax.custom_batching.custom_vmap` rule, so a ``vmap`` of any caller, at any depth, gets
the sweep on the CPU and never a batched LAPACK call there. On other platforms (a GPU) the
batched rule lowers to batched Cholesky instead (:func:`jax.lax.platform_dependent`): the
deadlock is the CPU's, and the sweep's n sequential updates of the whole matrix, each a pass
over the batch's memory, made the metric refresh the largest memory traffic of the batched
solver (``experiments/solver_bytes.py``).
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp

from .errors import ConfigError

JITTER = 1e-7  # relative to the mean diagonal


def true_float32(fn):
    """``fn`` traced with its float32 matrix products in true float32.

    JAX's default precision lets a GPU compute a float32 ``dot`` on TF32 tensor cores (10-bit
    mantissa) and a TPU in bfloat16 passes. That is fine for neural networks and wrong for
    this library's solvers: on an H100 the whole-body QP of the closed loop then missed its
    KKT tolerance in most control steps and returned non-finite solutions in some (measured:
    a median of 2222 of 2500 steps not converged and 76 failed among the successful walks of
    a 10,000-walk sweep, against 0 and 0 on the CPU). Every traced entry point of the library
    (DMPC and centralized solves, whole-body QP, measurements, closed-loop rollout) is wrapped
    in this, which sets ``jax.default_matmul_precision("highest")`` while tracing, unless the
    caller has chosen a default precision (``jax_default_matmul_precision`` set, globally or
    by the context manager): an explicit choice, e.g. ``"tensorfloat32"`` for speed, wins.
    """

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        if jax.config.jax_default_matmul_precision is not None:
            return fn(*args, **kwargs)
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return wrapped


def matmul_precision() -> str:
    """The float32 matrix-product precision :func:`true_float32` traces with now: the caller's
    choice, or "highest" (for benchmark and sweep records)."""
    chosen = jax.config.jax_default_matmul_precision
    return chosen if chosen is not None else "highest (true_float32)"


def _regularise(M: jnp.ndarray, jitter: float) -> jnp.ndarray:
    n = M.shape[-1]
    M = 0.5 * (M + M.T)
    return M + jitter * jnp.trace(M) / n * jnp.eye(n, dtype=M.dtype)


def sweep_inverse(M: jnp.ndarray, jitter: float = JITTER) -> jnp.ndarray:
    """Inverse of a symmetric positive definite matrix, shape=(n, n), by sweeping every pivot."""
    n = M.shape[-1]
    M = _regularise(M, jitter)

    def sweep(k, A):
        # a pivot <= 0: M is not (numerically) positive definite; NaN says so, as LAPACK's
        # Cholesky does (the unbatched and GPU paths), instead of an indefinite "inverse"
        # (before 2026-12-17 this path returned one); the solvers flag it as nonfinite
        return sweep_pivot(A, k, jnp.where(A[k, k] > 0, A[k, k], jnp.nan))

    # After sweeping all pivots the matrix holds -M^-1.
    return -jax.lax.fori_loop(0, n, sweep, M)


def sweep_pivot(A: jnp.ndarray, k, p) -> jnp.ndarray:
    """One step of the sweep operator (Goodnight 1979): pivot k of A, with pivot value p."""
    col = A[:, k]
    row = A[k, :]
    A = A - jnp.outer(col, row) / p
    A = A.at[k, :].set(row / p).at[:, k].set(col / p)
    return A.at[k, k].set(-1.0 / p)


def cholesky_factor_inverse(K: jnp.ndarray) -> jnp.ndarray:
    """``L^-1`` for the Cholesky factor ``K = L Lᵀ`` of an SPD matrix, shape=(n, n) (K read
    as given, no symmetrisation): LAPACK's (cuSOLVER's) Cholesky and one triangular solve of
    the identity. Batched on the CPU it is the deadlock of the module note."""
    L = jax.lax.linalg.cholesky(K, symmetrize_input=False)
    eye = jnp.eye(K.shape[-1], dtype=K.dtype)
    return jax.lax.linalg.triangular_solve(L, eye, left_side=True, lower=True)


def _factor_inverse(R):
    """R^-1 from the Cholesky factor of R as it is (its lower triangle)."""
    Li = cholesky_factor_inverse(R)
    return jnp.dot(Li.T, Li, precision="highest")


def cholesky_inverse(M: jnp.ndarray, jitter: float = JITTER) -> jnp.ndarray:
    """The same inverse through LAPACK's Cholesky (unbatched use only: see the module note)."""
    return _factor_inverse(_regularise(M, jitter))


def spd_inverse(
    M: jnp.ndarray, jitter: float = JITTER, mean_diag=None, *, minus=None, diag=None, gram=None
) -> jnp.ndarray:
    """Inverse of an SPD matrix, shape=(n, n): Cholesky when unbatched, the sweep under vmap.

    ``mean_diag``: M's mean diagonal (or a bound of it: the jitter is a fraction of it), when
    the caller has it cheaper than M's trace. Under ``vmap`` on a GPU a trace reads the whole
    matrix in a reduction of its own, and the symmetrisation ``(M + M^T) / 2`` a transpose:
    given the mean diagonal, the batched Cholesky's path is the factorisation of ``M + jitter
    mean_diag I`` as it is (cuSOLVER's potrf reads the lower triangle only: the symmetric
    matrix it factors is the lower triangle's), with no pass over M before it. The CPU's
    sweep still symmetrises (it reads both triangles).
    ``minus`` (n, n) and ``diag`` (n,), optional: the inverse is that of ``M - minus +
    diag(diag)`` (plus the Tikhonov term), formed where it is inverted: on a GPU inside the
    batched kernel (:mod:`jaxdmpc.gpu_inverse`), so that a Schur complement or a Gram matrix
    plus a diagonal is not a pass over the batch of its own. ``gram = (G, w)``, G (p, n) and
    w (p,), optional: plus ``Gᵀ diag(w) G`` (the interior point's Newton matrix from its
    parts, :func:`spd_factor`), in the kernel where :func:`gram_in_kernel` says so and the
    matrix is held in one tile (:func:`jaxdmpc.gpu_inverse.blocks`), else formed before it.
    Only with ``mean_diag``."""
    parts = (("minus", minus), ("diag", diag))
    if gram is not None:
        parts += (("gram_G", gram[0]), ("gram_w", gram[1]))
    extras = {k: v for k, v in parts if v is not None}
    if mean_diag is None:
        if extras:
            raise ValueError("spd_inverse: minus, diag and gram need mean_diag")
        return _spd_inverse(jitter)(M)
    md = jnp.asarray(mean_diag, M.dtype)
    return _spd_inverse_given(jitter, tuple(extras))(M, md, *extras.values())


def _env_choice(name: str, allowed: tuple[str, ...]) -> str:
    """The environment variable ``name`` (stripped, lower case; unset or empty: ``allowed[0]``,
    the default), or a ValueError naming it, its value and ``allowed``."""
    m = os.environ.get(name, "").strip().lower() or allowed[0]
    if m not in allowed:
        raise ValueError(f"{name}={m!r} is invalid: one of {allowed} allowed")
    return m


GPU_INVERSE_ENV = "JAXDMPC_GPU_INVERSE"  # "pallas" (default) or "cusolver", read when tracing
GPU_INVERSES = ("pallas", "cusolver")


def gpu_inverse_method() -> str:
    """How a batched :func:`spd_inverse` runs on an NVIDIA GPU: ``"pallas"`` (the default:
    :mod:`jaxdmpc.gpu_inverse`, one Triton program a matrix, the CPU's sweep) or ``"cusolver"``
    (batched Cholesky, a triangular solve and a product), from the environment variable
    ``JAXDMPC_GPU_INVERSE`` as it is when a program is traced."""
    return _env_choice(GPU_INVERSE_ENV, GPU_INVERSES)


GRAM_IN_KERNEL_ENV = "JAXDMPC_GRAM_IN_KERNEL"  # "1" (default) or "0", read when tracing


def gram_in_kernel() -> bool:
    """Whether a batched :func:`spd_inverse` with ``gram`` forms ``Gᵀ diag(w) G`` inside the
    Pallas kernel on a GPU ("1", the default since 2026-12-25) or by XLA before it
    (``JAXDMPC_GRAM_IN_KERNEL=0``), as the variable is when a program is traced. Inside, the
    interior point's iteration moves 186.5 KB a QP instead of 252.8 (compile-only H100
    listing); measured on an H200 at batch 8192, the interior point's QP 19.33 -> 17.94 ms
    (BENCHMARKS.md). The CPU ignores it (no kernel there: its bits are the same either
    way)."""
    v = os.environ.get(GRAM_IN_KERNEL_ENV, "1").strip() or "1"
    if v not in ("0", "1"):
        raise ValueError(f"{GRAM_IN_KERNEL_ENV}={v!r} is invalid: '0' or '1' allowed")
    return v == "1"


def _gpu_batched(cholesky_path, jitter: float, shape, given: bool = False, extras=()):
    """The CUDA branch of the batched inverse: the Pallas sweep for matrices of at most
    :data:`jaxdmpc.gpu_inverse.MAX_N` rows (unless :func:`gpu_inverse_method` says
    "cusolver"), else ``cholesky_path``. Same arguments as ``cholesky_path`` (``extras``: the
    names of the arguments after the mean diagonal, "minus", "diag", "gram_G" and "gram_w";
    the Gram term goes into the kernel where :func:`gram_in_kernel` says so and the matrix is
    one tile, else it is formed by XLA before it)."""
    from . import gpu_inverse

    if gpu_inverse_method() == "cusolver" or shape[-1] > gpu_inverse.MAX_N or len(shape) != 3:
        return cholesky_path
    if given:

        def kernel(A, m, *ex):
            kw = dict(zip(extras, ex, strict=True))
            if "gram_G" in kw:
                G, w = kw.pop("gram_G"), kw.pop("gram_w")
                if gram_in_kernel() and len(gpu_inverse.blocks(shape[-1])) == 1:
                    kw["gram"] = (G, w)
                else:
                    A = A + _gram(G, w)
            return gpu_inverse.batched_spd_inverse(A, jitter, m, **kw)

        return kernel
    return lambda A: gpu_inverse.batched_spd_inverse(A, jitter)


@functools.cache
def _spd_inverse(jitter: float):
    @jax.custom_batching.custom_vmap
    def inverse(M):
        return cholesky_inverse(M, jitter)

    @inverse.def_vmap
    def _rule(axis_size, in_batched, M):
        if not in_batched[0]:
            return cholesky_inverse(M, jitter), False
        # The deadlock is the CPU's: there the sweep; elsewhere batched Cholesky (cuSOLVER on
        # a GPU), one factorisation in place of n sequential full-matrix updates. The branch
        # is chosen when the program is lowered for its platform.
        factor = jax.vmap(lambda A: cholesky_inverse(A, jitter))
        return jax.lax.platform_dependent(
            M,
            cpu=jax.vmap(lambda A: sweep_inverse(A, jitter)),
            cuda=_gpu_batched(factor, jitter, M.shape),
            default=factor,
        ), True

    # custom_vmap has no reverse mode: the derivative is given here, d(R^-1) = -R^-1 dR R^-1
    # with R the regularised matrix, linear in dM and so transposable (jax.grad works).
    @jax.custom_jvp
    def differentiable(M):
        return inverse(M)

    @differentiable.defjvp
    def _jvp(primals, tangents):
        (M,), (dM,) = primals, tangents
        X = inverse(M)
        dR = _regularise(dM, jitter)  # the regularisation is linear in M: dR is its image
        return X, -jnp.dot(jnp.dot(X, dR, precision="highest"), X, precision="highest")

    return differentiable


def _tikhonov(M, jitter, mean_diag):
    return M + (jitter * mean_diag) * jnp.eye(M.shape[-1], dtype=M.dtype)


def _gram(G, w):
    """Gᵀ diag(w) G (batched over leading axes), as :func:`jaxdmpc.ipqp` formed it, in true
    float32 whatever the context: the batching and derivative rules that call it may run
    after the caller's :func:`true_float32` has returned (a ``vmap`` of a ``jit``)."""
    return jnp.matmul(jnp.swapaxes(G, -1, -2), w[..., None] * G, precision="highest")


def _formed(jitter: float, extras: tuple[str, ...]):
    """(M, md, *extras) -> M - minus + diag(diag) + Gᵀ diag(w) G + jitter md I, as the given
    path inverts it (``extras``: which of "minus", "diag", "gram_G", "gram_w" follow md)."""

    def formed(M, md, *ex):
        kw = dict(zip(extras, ex, strict=True))
        R = M - kw["minus"] if "minus" in kw else M
        R = R + jnp.diag(kw["diag"]) if "diag" in kw else R
        R = R + _gram(kw["gram_G"], kw["gram_w"]) if "gram_G" in kw else R
        return _tikhonov(R, jitter, md)

    return formed


@functools.cache
def _spd_inverse_given(jitter: float, extras: tuple[str, ...] = ()):
    formed = _formed(jitter, extras)

    @jax.custom_batching.custom_vmap
    def inverse(M, md, *ex):
        return _factor_inverse(formed(M, md, *ex))

    @inverse.def_vmap
    def _rule(axis_size, in_batched, M, md, *ex):
        args = [
            x if b else jnp.broadcast_to(x, (axis_size,) + x.shape)
            for x, b in zip((M, md, *ex), in_batched, strict=True)
        ]
        factor = jax.vmap(lambda *a: _factor_inverse(formed(*a)))
        return jax.lax.platform_dependent(
            *args,
            cpu=jax.vmap(lambda *a: sweep_inverse(formed(*a), 0.0)),
            cuda=_gpu_batched(factor, jitter, args[0].shape, given=True, extras=extras),
            default=factor,
        ), True

    @jax.custom_jvp
    def differentiable(M, md, *ex):
        return inverse(M, md, *ex)

    @differentiable.defjvp
    def _jvp(primals, tangents):
        X = inverse(*primals)
        if "gram_G" in extras:  # quadratic in G: the formed matrix's own derivative
            dR = jax.jvp(formed, primals, tangents)[1]
        else:  # the formed matrix is linear in its parts: dR is their image
            dR = formed(*tangents)
        dR = 0.5 * (dR + dR.T)  # (both inversions read it symmetrised)
        return X, -jnp.dot(jnp.dot(X, dR, precision="highest"), X, precision="highest")

    return differentiable


GUARD_FACTOR = 10.0  # each retry of spd_inverse_guarded raises the Tikhonov term this much
GUARD_RETRIES = 4  # ... this many times at most: from JITTER = 1e-7 to 1e-3 of the mean diagonal


def inverse_is_bad(X: jnp.ndarray) -> jnp.ndarray:
    """True unless the computed inverse ``X`` of an SPD matrix is finite with a positive
    diagonal (what :func:`spd_inverse_guarded` retries on)."""
    return ~(jnp.all(jnp.isfinite(X)) & jnp.all(jnp.diag(X) > 0))


def spd_inverse_guarded(
    M: jnp.ndarray, jitter: float = JITTER, mean_diag=None, *, minus=None, diag=None
) -> jnp.ndarray:
    """:func:`spd_inverse`, retried with a Tikhonov term GUARD_FACTOR times larger (at most
    GUARD_RETRIES times) while the inverse is not finite with a positive diagonal: for a
    matrix that is positive definite in exact arithmetic but not in float32 (a Schur
    complement of condition 1e9, formed by a subtraction, measured on a stiff height-tracking
    state). For a metric (a preconditioner) the larger term only damps the step along the
    nearly flat directions. The retries run in a ``lax.while_loop``: none where the first
    inverse is good (under ``vmap``: in the whole batch). Forward-mode differentiable;
    reverse mode is not (``while_loop``), unlike :func:`spd_inverse`: no caller needs it.
    ``mean_diag``, ``minus``, ``diag``: as for :func:`spd_inverse` (the retries' terms are
    fractions of the mean diagonal too; given it, a retry's term rides in ``diag``).
    """
    n = M.shape[-1]
    if mean_diag is None:
        if minus is not None or diag is not None:
            raise ValueError("spd_inverse_guarded: minus and diag need mean_diag")
        md = jnp.trace(M) / n
    else:
        md = jnp.asarray(mean_diag, M.dtype)
    base = jnp.zeros((n,), M.dtype) if diag is None else diag  # a retry's term rides on it

    def retry(c):
        k = c[1] + 1
        j = jitter * GUARD_FACTOR ** k.astype(M.dtype)
        if mean_diag is None:
            return spd_inverse(M + j * md * jnp.eye(n, dtype=M.dtype), jitter), k
        return spd_inverse(M, jitter, md, minus=minus, diag=base + j * md), k

    # (M is kept for the retries: the batched Cholesky factors its operand in place, so a
    # first try's matrix kept for them instead would be copied)
    X0 = spd_inverse(M, jitter, mean_diag, minus=minus, diag=diag)
    X, _ = jax.lax.while_loop(
        lambda c: inverse_is_bad(c[0]) & (c[1] < GUARD_RETRIES), retry, (X0, jnp.int32(0))
    )
    return X


def spd_solve(M: jnp.ndarray, b: jnp.ndarray, jitter: float = JITTER) -> jnp.ndarray:
    """M^-1 b for SPD M, shape=(n, n), b shape=(n,) or (n, k)."""
    return jnp.dot(spd_inverse(M, jitter), b, precision="highest")


FACTORS = ("auto", "cholesky", "inverse")
"""How :func:`spd_factor` factors an SPD system that is solved several times: ``"cholesky"``
(LAPACK's or cuSOLVER's factor, two triangular solves a right-hand side), ``"inverse"`` (the
explicit inverse, :func:`spd_inverse`: under ``vmap`` on a GPU the Pallas kernel of
:mod:`jaxdmpc.gpu_inverse`, one program a matrix; a right-hand side is then a product), or
``"auto"``: ``"inverse"`` on CUDA, ``"cholesky"`` elsewhere (chosen when the program is
lowered for its platform)."""


def check_factor(field: str, how) -> str:
    """``how`` if it is one of :data:`FACTORS`, else a ConfigError naming ``field``."""
    if not (isinstance(how, str) and how in FACTORS):
        raise ConfigError(field, how, "one of " + ", ".join(map(repr, FACTORS)))
    return how


def resolved_factor(how: str, device=None) -> str:
    """What ``how`` (one of :data:`FACTORS`) runs as on ``device`` (default JAX's first
    device): "auto" is "inverse" on an NVIDIA GPU (CUDA), else "cholesky" (for records)."""
    how = check_factor("how", how)
    if how != "auto":
        return how
    dev = device if device is not None else jax.devices()[0]
    version = str(getattr(getattr(dev, "client", None), "platform_version", "")).lower()
    cuda = dev.platform == "gpu" and "rocm" not in version and "hip" not in version
    return "inverse" if cuda else "cholesky"


def by_factor(how: str, cholesky, inverse, *args):
    """``cholesky(*args)`` or ``inverse(*args)`` as ``how`` (one of :data:`FACTORS`) says;
    ``"auto"`` is one :func:`jax.lax.platform_dependent` choice, ``inverse`` on CUDA, so both
    must return the same shapes. The one dispatch of :func:`spd_factor`,
    :func:`spd_factor_solve` and the ADMM's setup (:func:`jaxdmpc.admmqp.solve_box`)."""
    how = check_factor("how", how)
    if how == "auto":
        return jax.lax.platform_dependent(*args, cuda=inverse, default=cholesky)
    return (cholesky if how == "cholesky" else inverse)(*args)


def _cholesky_factor(K):
    return jax.scipy.linalg.cho_factor(K)[0]


def _cholesky_apply(F, r):
    return jax.scipy.linalg.cho_solve((F, False), r)


def spd_factor(K: jnp.ndarray, how: str = "auto", mean_diag=None, gram=None) -> jnp.ndarray:
    """The factor of an SPD matrix K, shape=(n, n), that :func:`spd_factor_solve` applies:
    for ``how = "cholesky"`` the upper Cholesky factor of ``jax.scipy.linalg.cho_factor`` (K
    read as given), for ``"inverse"`` :func:`spd_inverse` of K (its Tikhonov term ``JITTER``
    times ``mean_diag``, K's mean diagonal, or its trace's when not given), for ``"auto"`` the
    one :data:`FACTORS` says. Both are (n, n), so ``"auto"`` is one
    :func:`jax.lax.platform_dependent` choice; pass the same ``how`` to
    :func:`spd_factor_solve`. A matrix that is not positive definite in float32 gives NaN
    either way.

    Why. Under ``vmap`` on a GPU a batched Cholesky and each batched triangular solve are
    cuSOLVER or XLA kernels that pass over the whole batch's matrices; the kernel of
    :mod:`jaxdmpc.gpu_inverse` reads a matrix once and writes its inverse once (6x cuSOLVER's
    inverse at n = 40 on an H100, BENCHMARKS.md), and every solve after it is a product. On
    the CPU the library solves these systems one environment at a time, where LAPACK's
    factor is the cheaper. Under ``vmap`` on the CPU ``"cholesky"`` (and so ``"auto"``) is
    LAPACK's batched Cholesky, the deadlock of the module note, as before; ``"inverse"`` is
    the sweep there, plain XLA.

    ``gram = (G, w)``, G (p, n) and w (p,), optional: the factor of ``K + Gᵀ diag(w) G``
    (the interior point's Newton matrix), formed as :mod:`jaxdmpc.ipqp` did for the Cholesky
    path (so its bits are those of before), and for the inverse inside the kernel from its
    parts (:func:`spd_inverse`'s ``gram``): on a GPU with :func:`gram_in_kernel` no pass of
    XLA's writes ``w G`` and the matrix for the kernel to read back (BENCHMARKS.md: 66 of an
    iteration's 274 KB)."""
    if gram is None:

        def inverse(K):
            return spd_inverse(K, JITTER, mean_diag)

        return by_factor(how, _cholesky_factor, inverse, K)
    G, w = gram
    if mean_diag is None:
        mean_diag = (jnp.trace(K) + w @ jnp.sum(G * G, axis=-1)) / K.shape[-1]

    def cholesky_gram(K, G, w):
        return _cholesky_factor(K + _gram(G, w))

    def inverse_gram(K, G, w):
        return spd_inverse(K, JITTER, mean_diag, gram=(G, w))

    return by_factor(how, cholesky_gram, inverse_gram, K, G, w)


def spd_factor_solve(F: jnp.ndarray, r: jnp.ndarray, how: str = "auto") -> jnp.ndarray:
    """K^-1 r for ``F = spd_factor(K, how)``, r shape=(n,) or (n, k), with the same ``how``."""

    def product(F, r):
        return jnp.dot(F, r, precision="highest")

    return by_factor(how, _cholesky_apply, product, F, r)


def tril_inverse(L: jnp.ndarray) -> jnp.ndarray:
    """Inverse of a lower-triangular matrix with a nonzero diagonal, shape=(n, n), by forward
    substitution in a ``lax.fori_loop`` of n row updates: plain XLA operations, so a ``vmap``
    of it is no batched LAPACK call (the CPU deadlock of the module note). Row i of the
    inverse is (e_i - sum_{j<i} L_ij B_j) / L_ii, rows at and below i still zero."""
    n = L.shape[-1]
    eye = jnp.eye(n, dtype=L.dtype)

    def row(i, B):
        return B.at[i].set((eye[i] - jnp.dot(L[i], B, precision="highest")) / L[i, i])

    return jax.lax.fori_loop(0, n, row, jnp.zeros_like(L))


GPU_QR_ENV = "JAXDMPC_GPU_QR"  # how a vmapped householder_qr runs on CUDA, read when tracing
GPU_QRS = ("pallas", "xla")  # the first is the default


def gpu_qr_method() -> str:
    """How a ``vmap`` of :func:`householder_qr` runs on an NVIDIA GPU: ``"pallas"`` (the
    default since 2026-12-25: :mod:`jaxdmpc.gpu_qr`, one Triton program a matrix, the same
    algorithm; on an H200 at batch 8192 the interior point's QP 17.94 -> 16.63 ms and the
    ADMM's 8.38 -> 6.98 ms, BENCHMARKS.md) or ``"xla"`` (its reflections as XLA's loop,
    batched), from ``JAXDMPC_GPU_QR`` as it is when a program is traced. The CPU runs the XLA
    loop either way (its bits do not change)."""
    return _env_choice(GPU_QR_ENV, GPU_QRS)


@functools.cache
def _householder_qr_batched(unroll: bool):
    """:func:`householder_qr` with a ``vmap`` rule: the Pallas kernel on CUDA, the XLA
    reflections elsewhere (the branch chosen when the program is lowered)."""
    from . import gpu_qr

    @jax.custom_batching.custom_vmap
    def qr(A):
        return _householder_qr_xla(A, unroll)

    @qr.def_vmap
    def _rule(axis_size, in_batched, A):
        if not in_batched[0]:
            return _householder_qr_xla(A, unroll), (False, False)
        xla = jax.vmap(lambda a: _householder_qr_xla(a, unroll))
        return jax.lax.platform_dependent(
            A, cpu=xla, cuda=gpu_qr.batched_householder_qr, default=xla
        ), (True, True)

    # custom_vmap has no derivative rule: the XLA reflections' own (the same algorithm)
    @jax.custom_jvp
    def differentiable(A):
        return qr(A)

    @differentiable.defjvp
    def _jvp(primals, tangents):
        return jax.jvp(lambda a: _householder_qr_xla(a, unroll), primals, tangents)

    return differentiable


def householder_qr(A: jnp.ndarray, unroll: bool = False) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Complete QR of a tall matrix (see :func:`_householder_qr_xla`, the algorithm). Under
    ``vmap`` on CUDA one Pallas program a matrix (:mod:`jaxdmpc.gpu_qr`, n <= 128, m <= 32;
    :func:`gpu_qr_method`, ``JAXDMPC_GPU_QR=xla`` for the XLA loop); on the CPU always the
    XLA reflections. Differentiable either way (the derivative is the XLA loop's)."""
    from . import gpu_qr

    if gpu_qr_method() == "pallas" and A.ndim == 2 and gpu_qr.fits(*A.shape):
        return _householder_qr_batched(bool(unroll))(A)
    return _householder_qr_xla(A, unroll)


def _householder_qr_xla(A: jnp.ndarray, unroll: bool = False) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Complete QR of a tall matrix, shape=(n, m) with n >= m: ``A = Q R`` with Q (n, n)
    orthogonal and R (n, m) upper triangular (rows m and below zero), by m Householder
    reflections in plain XLA operations, so that a ``vmap`` of it is batched elementwise
    work and products, not a batched LAPACK call (the CPU deadlock of the module note).

    The reflections run on the n x m matrix alone (a ``lax.fori_loop`` of m rank-one
    updates); Q is formed at the end from them in the compact WY form ``Q = I - V T Vᵀ``
    (Schreiber and Van Loan 1989; LAPACK's larft: T upper triangular, m x m, by a loop of
    m small steps): one product of n x m by m x n instead of m rank-one updates of an n x n
    matrix. Why: on an H100 at batch 8192 the 74 x 18 QR of the whole-body QP's equalities
    took 16.4 ms by ``jnp.linalg.qr`` (cuSOLVER's geqrf and orgqr), 5.5 ms by reflections
    accumulated into Q step by step (BENCHMARKS.md, 2026-12-21). Signs may differ from
    LAPACK's: R's diagonal is not made positive. A zero column (rank deficiency) gives the
    identity as its reflection (tau = 0). ``unroll``: both loops unrolled (m steps each in
    the program, no while loop; same result), a candidate for the GPU, where a while loop's
    iteration may cost a kernel launch and a test of its condition (not measured yet:
    ``experiments/profile_admm_setup.py``)."""
    n, m = A.shape
    rows = jnp.arange(n)

    def reflect(k, st):
        R, V, tau = st
        x = jnp.where(rows >= k, R[:, k], 0.0)
        alpha = -jnp.where(R[k, k] >= 0, 1.0, -1.0) * jnp.sqrt(jnp.dot(x, x))
        v = x - alpha * (rows == k)
        vv = jnp.dot(v, v)
        t = jnp.where(vv > 0, 2.0 / jnp.where(vv > 0, vv, 1.0), 0.0)
        R = R - jnp.outer(t * v, jnp.dot(v, R, precision="highest"))
        return R, V.at[:, k].set(v), tau.at[k].set(t)

    zeros = jnp.zeros((n, m), A.dtype)
    R, V, tau = jax.lax.fori_loop(
        0, m, reflect, (A, zeros, jnp.zeros((m,), A.dtype)), unroll=m if unroll else None
    )
    W = jnp.dot(V.T, V, precision="highest")  # (m, m): v_j . v_i
    cols = jnp.arange(m)

    def larft(i, T):  # column i of T: -tau_i T[:, :i] (V[:, :i]ᵀ v_i), then tau_i on the diagonal
        w = jnp.where(cols < i, W[:, i], 0.0)
        return T.at[:, i].set(-tau[i] * jnp.dot(T, w, precision="highest") + tau[i] * (cols == i))

    T = jax.lax.fori_loop(0, m, larft, jnp.zeros((m, m), A.dtype), unroll=m if unroll else None)
    VT = jnp.dot(V, T, precision="highest")
    Q = jnp.eye(n, dtype=A.dtype) - jnp.dot(VT, V.T, precision="highest")
    return Q, jnp.where(rows[:, None] <= cols[None, :], R, 0.0)
