r"""Batched inverses of small SPD matrices in one Pallas kernel (Triton on a GPU).

Why. Under ``vmap`` on a GPU, :func:`jaxdmpc.linalg.spd_inverse` was cuSOLVER's batched
Cholesky, a NaN select on its status, a triangular solve of a broadcast identity and the
product ``L^-T L^-1``: four kernels and a regularising pass, each reading and writing whole
n x n matrices of every instance (about 77 KB an instance for n = 40 in float32; the
compile-only H100 listing, ``experiments/aot_kernels.py``). The DMPC forms two such inverses
in every metric refresh and two in its first guess. Here one program of a kernel inverts one
matrix held in registers: it reads the matrix (and its Tikhonov scale) once and writes the
inverse once, 2 n^2 floats an instance.

What. The same inverse as the CPU's batched path (:func:`jaxdmpc.linalg.sweep_inverse`): the
matrix symmetrised, ``(M + M^T) / 2``, plus ``jitter * mean_diag * I`` (``mean_diag`` given, or
the symmetrised matrix's own mean diagonal), inverted by the sweep operator (Gauss-Jordan
elimination on the diagonal pivots, Goodnight 1979) over its n pivots; a pivot that is not
positive (a matrix not positive definite in float32) makes the whole inverse NaN, as
LAPACK's and cuSOLVER's Cholesky paths do. So a GPU and the CPU run one algorithm, here in
a rank-one form on the matrix scaled to a largest diagonal entry of 1 (:func:`_sweep_blocks`),
as accurate as the CPU's in float32 at any scale (``tests/test_gpu_inverse.py``).

How. Triton needs power-of-two tensors: the matrix is held in power-of-two diagonal blocks
(:func:`blocks`; n = 40 in blocks of 32 and 8, its 1600 entries exactly, where one 64 x 64
tile would update 4096 a pivot), the padding of the last block an identity that is never
swept, masked loads and stores reading and writing the n x n matrix only. A pivot is one
rank-one update of each block (:func:`_sweep_blocks`), a column a masked sum (Triton has no
slicing). ``interpret=True`` runs the kernel on the CPU (the tests); :func:`reference` is the
same block code in plain XLA.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp

MAX_N = 64  # the largest n inverted here (one 64 x 64 float32 tile a program); above: cuSOLVER
GRAM_CHUNK = 8  # rows of G a product of the Gram term (``gram``): at 4 warps for n = 56, 128
# registers a thread and no spill (16: 166; 32: 243; ptxas for sm_90a)


def default_warps(n: int) -> int:
    """Triton warps a program (one matrix): 1 up to 2048 entries in its blocks (n = 40: 1600,
    128 registers a thread and no spill), else 4 (a 64 x 64 tile spills at 1 warp: ptxas for
    sm_90a, BENCHMARKS.md "The batched SPD inverse")."""
    return 1 if sum(blocks(n)) ** 2 <= 2048 else 4


def default_unroll(n: int) -> int:
    """Pivots a trip of the kernel's pivot loops: 4 for a single tile, 2 for two blocks (the
    fastest of 1, 2 and 4 alone on an H100 at n = 10 and n = 40, 2026-12-25:
    ``experiments/inverse_variants.py``; ptxas for sm_90a at the default warps: no spill at
    n = 10, 16, 20, 32, 40 and 64, a 16-byte one at 37).
    ``JAXDMPC_INVERSE_UNROLL`` (read when a program is traced) overrides it."""
    env = os.environ.get("JAXDMPC_INVERSE_UNROLL", "").strip()
    if not env:
        return 4 if len(blocks(n)) == 1 else 2
    if not (env.isdigit() and int(env) >= 1):
        raise ValueError(f"JAXDMPC_INVERSE_UNROLL={env!r} is invalid: an integer >= 1 allowed")
    return int(env)


def default_row(n: int) -> str:
    """How a pivot's row is had in the first block: "column" (the column serves as the row,
    by symmetry: a layout conversion on a GPU) or "reduce" (a masked reduction of its own,
    in the row's layout): "reduce" for two blocks, "column" for a single tile (the faster
    of the two on an H100 at n = 40 and n = 10 with :func:`default_unroll`'s trips).
    ``JAXDMPC_INVERSE_ROW`` (read when a program is traced) overrides it."""
    env = os.environ.get("JAXDMPC_INVERSE_ROW", "").strip()
    if env and env not in ("column", "reduce"):
        raise ValueError(f"JAXDMPC_INVERSE_ROW={env!r} is invalid: 'column' or 'reduce' allowed")
    return env or ("column" if len(blocks(n)) == 1 else "reduce")


def tile_size(n: int) -> int:
    """The power of two (at least 16) whose square tile holds an n x n matrix."""
    return max(16, 1 << (int(n) - 1).bit_length())


def blocks(n: int) -> tuple[int, ...]:
    """The power-of-two diagonal blocks an n x n matrix is held in: (P1, P2) with P1 the
    largest power of two below n and P2 the smallest that holds the rest (40: (32, 8), 1600
    entries where one 64 x 64 tile has 4096), or one tile (:func:`tile_size`) where n is at
    most 16, a power of two, or the rest would need a block as large as the first."""
    n = int(n)
    if n <= 16:
        return (tile_size(n),)
    P1 = 1 << (n.bit_length() - 1)
    if P1 == n:
        return (n,)
    P2 = max(4, 1 << (n - P1 - 1).bit_length())
    return (2 * P1,) if P2 >= P1 else (P1, P2)


def _iota(P):
    return jax.lax.broadcasted_iota(jnp.int32, (P,), 0)


def _sym(L00, L10, L01, L11):
    """The symmetrised blocks (M + M^T) / 2: diagonal blocks and the lower off-diagonal."""
    A00 = 0.5 * (L00 + L00.T)
    if L11 is None:
        return A00, None, None
    return A00, 0.5 * (L10 + L01.T), 0.5 * (L11 + L11.T)


def _add_diagonal(A, d0, d1):
    """The symmetric blocks ``A`` (:func:`_sym`) plus diag(d), d in its blocks (d0, d1)."""
    A00, A10, A11 = A
    r = _iota(A00.shape[0])
    A00 = A00 + jnp.where(r[:, None] == r[None, :], d0[:, None], 0.0)
    if A11 is not None:
        r = _iota(A11.shape[0])
        A11 = A11 + jnp.where(r[:, None] == r[None, :], d1[:, None], 0.0)
    return A00, A10, A11


def _pivots(step, n: int, c, unroll: int):
    """``step(k, c)`` for k = 0..n-1: a loop of trips of ``unroll`` pivots each (Pallas'
    Triton lowering unrolls no loop itself), the pivots of a last partial trip and all of
    them where ``unroll >= n`` as straight-line code with static k."""
    u = max(1, min(int(unroll), n))
    trips = n // u if u < n else 0
    if trips:

        def trip(t, c):
            for j in range(u):
                c = step(t * u + j, c)
            return c

        c = jax.lax.fori_loop(0, trips, trip, c)
    for k in range(trips * u, n):
        c = step(k, c)
    return c


def _sweep_blocks(A00, A10, A11, n: int, jitter: float, md, unroll: int = 1, row: str = "column"):
    """-(the sweep of all n pivots) of the symmetric matrix [[A00, A10^T], [A10, A11]] plus
    ``jitter * md * I`` (``md`` None: its own mean diagonal): its inverse, as the blocks
    (X00, X10, X11), zero outside the n x n matrix. A00 holds pivots 0..P1-1 (all of them
    real, or the first n of a single tile), A11 (None for a single tile) the others.

    Each pivot k is one rank-one update of every block, A - (c - e_k)(c - e_k)^T / p with
    c = A[:, k] (a masked sum: Triton has no slicing; the matrix stays symmetric, so the
    column serves as the row) and p = A_kk: the sweep operator (Goodnight 1979) in one
    product a block, up to +2 on each swept diagonal entry, which no later pivot reads and
    the end takes off; on the matrix scaled so that its largest diagonal entry is 1 (the
    rank-one form's rounding is relative only for pivots of at most 1), scaled back at the
    end. A pivot that is not
    positive (not positive definite in float32) makes the whole result NaN, as Cholesky's
    paths do."""
    P1 = A00.shape[0]
    n1 = min(n, P1)
    r1 = _iota(P1)
    i0, j0 = r1[:, None], r1[None, :]
    in00 = (i0 < n1) & (j0 < n1)
    eye0 = jnp.where(i0 == j0, 1.0, 0.0).astype(A00.dtype)
    if A11 is not None:
        P2 = A11.shape[0]
        n2 = n - P1
        r2 = _iota(P2)
        i2, j2 = r2[:, None], r2[None, :]
        in11 = (i2 < n2) & (j2 < n2)
        in10 = (i2 < n2) & (j0 < P1)
        eye1 = jnp.where(i2 == j2, 1.0, 0.0).astype(A00.dtype)
    if md is None:
        tr = jnp.sum(jnp.where(in00, A00 * eye0, 0.0))
        if A11 is not None:
            tr = tr + jnp.sum(jnp.where(in11, A11 * eye1, 0.0))
        md = tr / n
    t = jitter * md
    A00 = jnp.where(in00, A00 + t * eye0, eye0)  # the padding: an identity, never swept
    if A11 is not None:
        A10 = jnp.where(in10, A10, 0.0)
        A11 = jnp.where(in11, A11 + t * eye1, eye1)

    # Scaled first, so that its largest diagonal entry is 1: the rank-one form's "1" of e_k
    # has no units, so its rounding is eps p on a column and eps p^2 on a swept diagonal,
    # relative; with every pivot at most 1 (a pivot is at most its diagonal entry) it is eps.
    # (Found in review: at a scale of 1e3 the unscaled form lost 10 % on the diagonal in
    # float32. One scalar: a diagonal scaling held 40 more registers a thread.)
    top = jnp.max(jnp.where(in00, A00 * eye0, -jnp.inf))
    if A11 is not None:
        top = jnp.maximum(top, jnp.max(jnp.where(in11, A11 * eye1, -jnp.inf)))
    sigma = 1.0 / jnp.where(top > 0, top, jnp.nan)
    A00 = jnp.where(in00, A00 * sigma, eye0)
    if A11 is not None:
        A10 = A10 * sigma
        A11 = jnp.where(in11, A11 * sigma, eye1)

    def recip(p):
        return 1.0 / jnp.where(p > 0, p, jnp.nan)  # not positive definite: NaN

    def first(k, c):
        A00, A10, A11 = c
        e = r1 == k
        c0 = jnp.sum(jnp.where(e[None, :], A00, 0.0), axis=1)  # A[:, k], block 0
        q = recip(jnp.sum(jnp.where(e, c0, 0.0)))
        cm0 = c0 - jnp.where(e, 1.0, 0.0)
        if row == "reduce":  # A[k, :] by a reduction of its own, in the row's layout
            rm0 = jnp.sum(jnp.where(e[:, None], A00, 0.0), axis=0) - jnp.where(e, 1.0, 0.0)
        else:  # the column serves as the row (a layout conversion on a GPU)
            rm0 = cm0
        A00 = A00 - cm0[:, None] * (q * rm0)[None, :]
        if A11 is not None:
            c1 = jnp.sum(jnp.where(e[None, :], A10, 0.0), axis=1)  # A[:, k], block 1
            A10 = A10 - c1[:, None] * (q * rm0)[None, :]
            A11 = A11 - c1[:, None] * (q * c1)[None, :]
        return A00, A10, A11

    def second(k, c):
        A00, A10, A11 = c
        e = r2 == k
        d0 = jnp.sum(jnp.where(e[:, None], A10, 0.0), axis=0)  # A[:, P1 + k], block 0
        d1 = jnp.sum(jnp.where(e[None, :], A11, 0.0), axis=1)  # ..., block 1
        q = recip(jnp.sum(jnp.where(e, d1, 0.0)))
        dm1 = d1 - jnp.where(e, 1.0, 0.0)
        A00 = A00 - d0[:, None] * (q * d0)[None, :]
        A10 = A10 - dm1[:, None] * (q * d0)[None, :]
        A11 = A11 - dm1[:, None] * (q * dm1)[None, :]
        return A00, A10, A11

    c = _pivots(first, n1, (A00, A10, A11), unroll)
    if A11 is not None:
        c = _pivots(second, n2, c, unroll)
    A00, A10, A11 = c
    # (sigma A)^-1 = A^-1 / sigma
    X00 = jnp.where(in00, (2.0 * eye0 - A00) * sigma, 0.0)
    if A11 is None:
        return X00, None, None
    X10 = jnp.where(in10, -A10 * sigma, 0.0)
    return X00, X10, jnp.where(in11, (2.0 * eye1 - A11) * sigma, 0.0)


def batched_spd_inverse(
    M: jnp.ndarray,
    jitter: float,
    mean_diag: jnp.ndarray | None = None,
    *,
    minus: jnp.ndarray | None = None,
    diag: jnp.ndarray | None = None,
    gram: tuple[jnp.ndarray, jnp.ndarray] | None = None,
    interpret: bool = False,
    num_warps: int | None = None,
    unroll: int | None = None,
    row: str | None = None,
    gram_chunk: int = GRAM_CHUNK,
) -> jnp.ndarray:
    """Inverses of ``(R + R^T) / 2 + jitter * mean_diag * I``, ``R = M - minus + diag(diag)
    + Gᵀ diag(w) G``, M shape=(B, n, n), n <= MAX_N.

    ``mean_diag`` shape=(B,): each matrix's Tikhonov scale (default: its own mean diagonal);
    ``minus`` shape=(B, n, n) and ``diag`` shape=(B, n), optional: formed in the kernel, so
    that a matrix made of a product and a correction (a Schur complement C - B^T A^-1 B, a
    Gram matrix plus a diagonal) is not formed by a pass of its own; ``gram = (G, w)``, G
    shape=(B, p, n) and w shape=(B, p), likewise: the interior point's Newton matrix ``Hr +
    Grᵀ diag(w) Gr`` (:mod:`jaxdmpc.ipqp`) from its parts, G read in chunks of ``gram_chunk``
    rows (a power of two; 8: no more registers than the plain inverse at n = 56,
    BENCHMARKS.md), for matrices held in one tile (:func:`blocks`; else a ValueError). One
    Pallas program a
    matrix, in the blocks of :func:`blocks` (``interpret``: Pallas' interpreter, for the
    CPU); ``num_warps``: Triton's warps a program (default :func:`default_warps`);
    ``unroll``, ``row``: the pivot loop's code (defaults :func:`default_unroll`,
    :func:`default_row`; the same inverse up to rounding).
    """
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    B, n, n2 = M.shape
    if n != n2 or n > MAX_N:
        raise ValueError(f"M shape={M.shape}: square matrices of at most {MAX_N} rows allowed")
    if row not in (None, "column", "reduce"):
        raise ValueError(f"row={row!r}: 'column' or 'reduce' allowed")
    if unroll is not None and not (isinstance(unroll, int) and unroll >= 1):
        raise ValueError(f"unroll={unroll!r}: an integer >= 1 allowed")
    bs = blocks(n)
    P = sum(bs)
    dtype = M.dtype
    given = mean_diag is not None
    extras = []
    if given:  # the scale rides in a (B, 16) block (Triton: power-of-two blocks), slot 0
        extras.append(jnp.zeros((B, 16), dtype).at[:, 0].set(jnp.asarray(mean_diag, dtype)))
    if minus is not None:
        if minus.shape != M.shape:
            raise ValueError(f"minus shape={minus.shape}: M's shape {M.shape} allowed")
        extras.append(jnp.asarray(minus, dtype))
    if diag is not None:
        if diag.shape != (B, n):
            raise ValueError(f"diag shape={diag.shape}: shape {(B, n)} allowed")
        extras.append(jnp.asarray(diag, dtype))

    if gram is not None and gram[0].shape[-2] == 0:
        gram = None  # no rows: no term
    if gram is not None:
        G, w = (jnp.asarray(x, dtype) for x in gram)
        if len(bs) != 1:
            raise ValueError(f"gram with M shape={M.shape}: matrices held in one tile allowed")
        if G.ndim != 3 or G.shape[0] != B or G.shape[2] != n or w.shape != G.shape[:2]:
            raise ValueError(
                f"gram shapes G={G.shape}, w={w.shape}: G (B, p, n) and w (B, p) with "
                f"(B, n) = {(B, n)} allowed"
            )
        if gram_chunk < 1 or gram_chunk & (gram_chunk - 1):
            raise ValueError(f"gram_chunk={gram_chunk}: a power of two allowed")
        extras += [G, w]
    p = 0 if gram is None else gram[0].shape[1]
    chunks = -(-p // gram_chunk)

    def part(ref, r0, nr, c0, nc):
        """Rows r0.. (nr of them) and columns c0.. of the block of ``ref``, outside n zero."""
        i = r0 + jax.lax.broadcasted_iota(jnp.int32, (1, nr, nc), 1)
        j = c0 + jax.lax.broadcasted_iota(jnp.int32, (1, nr, nc), 2)
        return ref.at[pl.ds(0, 1), pl.ds(r0, nr), pl.ds(c0, nc)], (i < n) & (j < n)

    def vec(ref, r0, nr):
        i = r0 + jax.lax.broadcasted_iota(jnp.int32, (1, nr), 1)
        return plt.load(ref.at[pl.ds(0, 1), pl.ds(r0, nr)], mask=i < n, other=0.0)[0]

    def kernel(m_ref, *refs):
        o_ref = refs[-1]
        x_refs = list(refs[:-1])
        md_ref = x_refs.pop(0) if given else None
        minus_ref = x_refs.pop(0) if minus is not None else None
        diag_ref = x_refs.pop(0) if diag is not None else None
        g_ref, w_ref = (x_refs.pop(0), x_refs.pop(0)) if gram is not None else (None, None)
        s = None
        if given:
            sc = md_ref[0]
            s = jnp.sum(jnp.where(_iota(16) == 0, sc, 0.0))
        P1 = bs[0]
        shapes = {"00": (0, P1, 0, P1)}
        if len(bs) == 2:
            P2 = bs[1]
            shapes.update({"10": (P1, P2, 0, P1), "01": (0, P1, P1, P2), "11": (P1, P2, P1, P2)})
        L = {}
        for key, sh in shapes.items():
            ref, mask = part(m_ref, *sh)
            L[key] = plt.load(ref, mask=mask, other=0.0)[0]
            if minus_ref is not None:
                ref, mask = part(minus_ref, *sh)
                L[key] = L[key] - plt.load(ref, mask=mask, other=0.0)[0]
        for c in range(chunks):  # (one tile: L is L["00"] alone)
            r0, C = c * gram_chunk, gram_chunk
            i = r0 + jax.lax.broadcasted_iota(jnp.int32, (1, C, P1), 1)
            j = jax.lax.broadcasted_iota(jnp.int32, (1, C, P1), 2)
            rows = g_ref.at[pl.ds(0, 1), pl.ds(r0, C), pl.ds(0, P1)]
            Gc = plt.load(rows, mask=(i < p) & (j < n), other=0.0)[0]
            k = r0 + jax.lax.broadcasted_iota(jnp.int32, (1, C), 1)
            wc = plt.load(w_ref.at[pl.ds(0, 1), pl.ds(r0, C)], mask=k < p, other=0.0)[0]
            L["00"] = L["00"] + jnp.dot(
                (Gc * wc[:, None]).T, Gc, precision=jax.lax.Precision.HIGHEST,
                preferred_element_type=dtype,
            )  # fmt: skip
        A = _sym(L["00"], L.get("10"), L.get("01"), L.get("11"))
        if diag_ref is not None:
            A = _add_diagonal(
                A, vec(diag_ref, 0, P1), vec(diag_ref, P1, bs[1]) if A[2] is not None else None
            )
        X00, X10, X11 = _sweep_blocks(
            *A, n, jitter, s, unroll or default_unroll(n), row or default_row(n)
        )
        out = {"00": X00} if X10 is None else {"00": X00, "10": X10, "01": X10.T, "11": X11}
        for key, val in out.items():
            ref, mask = part(o_ref, *shapes[key])
            plt.store(ref, val[None], mask=mask)

    return pl.pallas_call(
        kernel,
        grid=(B,),
        in_specs=[pl.BlockSpec((1, P, P), lambda b: (b, 0, 0))]
        + ([pl.BlockSpec((1, 16), lambda b: (b, 0))] if given else [])
        + ([pl.BlockSpec((1, P, P), lambda b: (b, 0, 0))] if minus is not None else [])
        + ([pl.BlockSpec((1, P), lambda b: (b, 0))] if diag is not None else [])
        + (
            [
                pl.BlockSpec((1, chunks * gram_chunk, P), lambda b: (b, 0, 0)),
                pl.BlockSpec((1, chunks * gram_chunk), lambda b: (b, 0)),
            ]
            if gram is not None
            else []
        ),
        out_specs=pl.BlockSpec((1, P, P), lambda b: (b, 0, 0)),
        out_shape=jax.ShapeDtypeStruct((B, n, n), dtype),
        interpret=interpret,
        compiler_params=plt.CompilerParams(num_warps=num_warps or default_warps(n)),
    )(M, *extras)


@functools.cache
def reference(jitter: float):
    """The same inverse in plain XLA operations, one matrix (the kernel's own block code, for
    tests): ``reference(jitter)(M, mean_diag=None, minus=None, diag=None)``."""

    def one(M, md=None, minus=None, diag=None):
        n = M.shape[-1]
        M = M if minus is None else M - minus
        M = M if diag is None else M + jnp.diag(diag)
        bs = blocks(n)
        T = jnp.zeros((sum(bs),) * 2, M.dtype).at[:n, :n].set(M)
        P1 = bs[0]
        loop = (default_unroll(n), default_row(n))  # the kernel's pivot loop
        if len(bs) == 1:
            X00, _, _ = _sweep_blocks(*_sym(T, None, None, None), n, jitter, md, *loop)
            return X00[:n, :n]
        A = _sym(T[:P1, :P1], T[P1:, :P1], T[:P1, P1:], T[P1:, P1:])
        X00, X10, X11 = _sweep_blocks(*A, n, jitter, md, *loop)
        X = jnp.block([[X00, X10.T], [X10, X11]])
        return X[:n, :n]

    return one
