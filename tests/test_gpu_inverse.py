"""The batched SPD inverse's Pallas kernel (jaxdmpc.gpu_inverse) and its use on a GPU.

The kernel runs here in Pallas' interpret mode (the CPU has no Triton); its Triton lowering is
checked without a GPU (``lowering_platforms=("cuda",)``), its speed needs the GPU
(``experiments/gpu_inverse_bench.py``).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdmpc import gpu_inverse, linalg

# float64, condition numbers ~1e3: rounding of a few thousand eps against numpy's inverse,
# relative to each inverse's largest entry (its small entries carry the large ones' rounding)
F64_RTOL = 1e-10
# float32 against the CPU's sweep (the same algorithm; the kernel's rank-one form on the
# matrix scaled to a unit diagonal): relative to the largest entry, a few float32 eps times
# the condition number
F32_RTOL = 1e-4
# float32 against float64, entry (i, j) relative to sqrt(X_ii X_jj), on matrices D R D with R
# of condition ~10 and D spanning 400x, at scales 1e-3 to 1e5: both sweeps measured at
# 2e-7 to 7e-7 (the unscaled rank-one form lost 1e-1 at a scale of 1e3, eps p^2 on a swept
# diagonal)
F32_SCALED_RTOL = 1e-5


def _spd(rng, B, n, shift=1.0):
    G = rng.normal(size=(B, n, n))
    return G @ G.transpose(0, 2, 1) + shift * np.eye(n)


@pytest.mark.parametrize("n", [5, 10, 16, 20, 37, 40, 64])
def test_kernel_is_the_regularised_inverse_in_float64(n):
    rng = np.random.default_rng(n)
    Ms = _spd(rng, 3, n)
    Ms[0] += 1e-3 * rng.normal(size=(n, n))  # not symmetric: the kernel reads (M + M^T) / 2
    md = np.array([3.0, 0.5, 2.0])
    jit = 1e-3  # large enough that a term left out or doubled fails the check
    sym = 0.5 * (Ms + Ms.transpose(0, 2, 1))
    own = np.trace(sym, axis1=1, axis2=2) / n
    with jax.enable_x64(True):
        for given, scale in ((md, md), (None, own)):
            ref = np.linalg.inv(sym + jit * scale[:, None, None] * np.eye(n))
            arg = None if given is None else jnp.asarray(given)
            got = gpu_inverse.batched_spd_inverse(jnp.asarray(Ms), jit, arg, interpret=True)
            atol = F64_RTOL * np.abs(ref).max()
            np.testing.assert_allclose(got, ref, rtol=F64_RTOL, atol=atol)
            one = jax.vmap(gpu_inverse.reference(jit))
            xla = one(jnp.asarray(Ms)) if given is None else one(jnp.asarray(Ms), arg)
            np.testing.assert_allclose(xla, ref, rtol=F64_RTOL, atol=atol)


@pytest.mark.parametrize("n", [10, 37, 40])
@pytest.mark.parametrize("unroll", [1, 2, 3, 64])
@pytest.mark.parametrize("row", ["column", "reduce"])
def test_every_pivot_loop_variant_is_the_inverse_in_float64(n, unroll, row):
    # unroll 3 leaves a partial last trip (32 = 3 * 10 + 2), 64 unrolls every pivot
    rng = np.random.default_rng(n + unroll)
    Ms = _spd(rng, 2, n)
    md = np.array([3.0, 0.5])
    with jax.enable_x64(True):
        ref = np.linalg.inv(Ms + 1e-3 * md[:, None, None] * np.eye(n))
        got = gpu_inverse.batched_spd_inverse(
            jnp.asarray(Ms), 1e-3, jnp.asarray(md), unroll=unroll, row=row, interpret=True
        )
        atol = F64_RTOL * np.abs(ref).max()
        np.testing.assert_allclose(got, ref, rtol=F64_RTOL, atol=atol)


def test_pivot_loop_settings_are_checked(monkeypatch):
    M = jnp.eye(10)[None]
    with pytest.raises(ValueError, match="row='rows'"):
        gpu_inverse.batched_spd_inverse(M, 1e-7, row="rows", interpret=True)
    with pytest.raises(ValueError, match="unroll=0"):
        gpu_inverse.batched_spd_inverse(M, 1e-7, unroll=0, interpret=True)
    monkeypatch.setenv("JAXDMPC_INVERSE_ROW", "diagonal")
    with pytest.raises(ValueError, match="JAXDMPC_INVERSE_ROW='diagonal'"):
        gpu_inverse.default_row(40)
    monkeypatch.setenv("JAXDMPC_INVERSE_ROW", "column")
    monkeypatch.setenv("JAXDMPC_INVERSE_UNROLL", "two")
    with pytest.raises(ValueError, match="JAXDMPC_INVERSE_UNROLL='two'"):
        gpu_inverse.default_unroll(40)
    monkeypatch.setenv("JAXDMPC_INVERSE_UNROLL", "3")
    assert gpu_inverse.default_row(40) == "column" and gpu_inverse.default_unroll(40) == 3
    monkeypatch.delenv("JAXDMPC_INVERSE_ROW")
    monkeypatch.delenv("JAXDMPC_INVERSE_UNROLL")
    assert (gpu_inverse.default_row(40), gpu_inverse.default_unroll(40)) == ("reduce", 2)
    assert (gpu_inverse.default_row(10), gpu_inverse.default_unroll(10)) == ("column", 4)


def test_blocks_hold_the_matrix():
    """Power-of-two blocks that hold n, the first the largest power of two below it."""
    assert gpu_inverse.blocks(40) == (32, 8)  # the paper's n_b: no padding
    assert gpu_inverse.blocks(37) == (32, 8)  # the last block padded
    assert gpu_inverse.blocks(10) == (16,) and gpu_inverse.blocks(64) == (64,)
    assert gpu_inverse.blocks(63) == (64,)  # a second block as large as the first: one tile
    for n in range(1, 65):
        bs = gpu_inverse.blocks(n)
        assert sum(bs) >= n and all(b & (b - 1) == 0 for b in bs)


def test_kernel_matches_the_cpu_sweep_in_float32():
    rng = np.random.default_rng(1)
    Ms = jnp.asarray(_spd(rng, 4, 40, 0.1), jnp.float32)
    md = jnp.trace(Ms, axis1=1, axis2=2) / 40
    got = gpu_inverse.batched_spd_inverse(Ms, linalg.JITTER, md, interpret=True)
    ref = jax.vmap(lambda M, m: linalg.spd_inverse(M, linalg.JITTER, m))(Ms, md)  # CPU: sweep
    err = jnp.max(jnp.abs(got - ref), axis=(1, 2)) / jnp.max(jnp.abs(ref), axis=(1, 2))
    assert float(jnp.max(err)) < F32_RTOL


@pytest.mark.parametrize("n", [10, 37, 40])
def test_kernel_is_scale_invariant_in_float32(n):
    """Badly scaled but well conditioned once equilibrated: the kernel's block code is as
    accurate as the CPU's sweep at every scale (its rank-one form is exact only in relative
    terms for pivots of at most 1, hence the unit diagonal it sweeps)."""
    rng = np.random.default_rng(20 + n)
    G = rng.normal(size=(3, n, n))
    R = G @ G.transpose(0, 2, 1) / n + np.eye(n)
    d = np.exp(rng.uniform(-3.0, 3.0, size=(3, n)))
    for scale in (1e-3, 1e3, 1e5):
        M = (scale * d[:, :, None] * R * d[:, None, :]).astype(np.float32)
        md = np.trace(M, axis1=1, axis2=2) / n
        ref = np.linalg.inv(M.astype(np.float64) + linalg.JITTER * md[:, None, None] * np.eye(n))
        w = np.sqrt(np.einsum("bii->bi", ref))
        w = w[:, :, None] * w[:, None, :]
        Mj, mj = jnp.asarray(M), jnp.asarray(md, jnp.float32)
        got = jax.vmap(gpu_inverse.reference(linalg.JITTER))(Mj, mj)
        cpu = jax.vmap(lambda A, m: linalg.spd_inverse(A, linalg.JITTER, m))(Mj, mj)
        for X in (got, cpu):
            assert np.max(np.abs(np.asarray(X, np.float64) - ref) / w) < F32_SCALED_RTOL, scale
    if n == 40:  # the kernel itself, once
        X = gpu_inverse.batched_spd_inverse(Mj, linalg.JITTER, mj, interpret=True)
        assert np.max(np.abs(np.asarray(X, np.float64) - ref) / w) < F32_SCALED_RTOL


def test_a_matrix_not_positive_definite_is_nan_alone():
    rng = np.random.default_rng(2)
    Ms = _spd(rng, 3, 12).astype(np.float32)
    Ms[1] = -Ms[1]
    got = np.asarray(gpu_inverse.batched_spd_inverse(jnp.asarray(Ms), 1e-7, interpret=True))
    assert np.isnan(got[1]).all()
    assert np.isfinite(got[[0, 2]]).all()
    # the guard's retry test reads it as bad, as it reads Cholesky's NaN
    assert bool(linalg.inverse_is_bad(jnp.asarray(got[1])))
    # a pivot of the second block (n = 37: blocks of 32 and 8, padded) that is not positive
    Ms = np.broadcast_to(np.eye(37, dtype=np.float32), (2, 37, 37)).copy()
    Ms[0, 35, 35] = -1.0
    Ms[1, 0, 0] = -1.0  # (and one of the first)
    one = jnp.ones((2,), jnp.float32)
    got = gpu_inverse.batched_spd_inverse(jnp.asarray(Ms), 1e-7, one, interpret=True)
    assert np.isnan(np.asarray(got)).all()


def test_bad_shapes_and_settings_are_named():
    with pytest.raises(ValueError, match="shape=.*at most 64 rows"):
        gpu_inverse.batched_spd_inverse(jnp.zeros((2, 65, 65)), 1e-7, interpret=True)
    with pytest.raises(ValueError, match="shape=.*square"):
        gpu_inverse.batched_spd_inverse(jnp.zeros((2, 4, 5)), 1e-7, interpret=True)


def test_gpu_inverse_method_reads_the_environment(monkeypatch):
    monkeypatch.delenv(linalg.GPU_INVERSE_ENV, raising=False)
    assert linalg.gpu_inverse_method() == "pallas"
    monkeypatch.setenv(linalg.GPU_INVERSE_ENV, "cuSOLVER")
    assert linalg.gpu_inverse_method() == "cusolver"
    monkeypatch.setenv(linalg.GPU_INVERSE_ENV, "magma")
    with pytest.raises(ValueError, match="JAXDMPC_GPU_INVERSE='magma' is invalid"):
        linalg.gpu_inverse_method()


def _lower_for_h100(fn, *args) -> str:
    """``fn``'s StableHLO for CUDA, lowered here without a GPU (as tests/test_fused.py)."""
    from jax.sharding import AbstractDevice, AbstractMesh, use_abstract_mesh

    h100 = AbstractMesh(
        (), (), abstract_device=AbstractDevice("NVIDIA H100 80GB HBM3", None, "cuda")
    )
    with use_abstract_mesh(h100):
        return fn.trace(*args).lower(lowering_platforms=("cuda",)).as_text()


@pytest.mark.parametrize("given", [False, True])
def test_vmapped_inverse_on_a_gpu_is_the_kernel(monkeypatch, given):
    """Lowered for CUDA, a vmapped spd_inverse (40 x 40: the balance metric's) is one Triton
    program a matrix, no cuSOLVER call; ``JAXDMPC_GPU_INVERSE=cusolver`` restores batched
    Cholesky; above MAX_N rows it is Cholesky either way. For the CPU: the sweep's loop."""
    A = jnp.broadcast_to(2.0 * jnp.eye(40), (4, 40, 40))
    md = jnp.full((4,), 2.0)

    def fn(n):
        if given:
            return jax.jit(jax.vmap(lambda M, m: linalg.spd_inverse(M[:n, :n], mean_diag=m)))
        return jax.jit(jax.vmap(lambda M, m: linalg.spd_inverse(M[:n, :n])))

    monkeypatch.delenv(linalg.GPU_INVERSE_ENV, raising=False)
    gpu = _lower_for_h100(fn(40), A, md)
    assert "__gpu$xla.gpu.triton" in gpu and "cusolver" not in gpu
    assert "grid_x = 4 : i32" in gpu
    cpu = jax.jit(fn(40)).trace(A, md).lower(lowering_platforms=("cpu",)).as_text()
    assert "custom_call" not in cpu and "stablehlo.while" in cpu
    monkeypatch.setenv(linalg.GPU_INVERSE_ENV, "cusolver")
    gpu = _lower_for_h100(fn(40), A, md)
    assert "cusolver_potrf" in gpu and "triton" not in gpu
    monkeypatch.delenv(linalg.GPU_INVERSE_ENV)
    big = jnp.broadcast_to(2.0 * jnp.eye(80), (2, 80, 80))
    gpu = _lower_for_h100(fn(80), big, md[:2])
    assert "cusolver_potrf" in gpu and "triton" not in gpu


@pytest.mark.parametrize("n", [10, 20, 37, 40])
def test_minus_and_diag_are_formed_in_the_inversion(n):
    """inverse(M - minus + diag(d) + jitter md I): the kernel, the library's batched (the
    CPU's sweep) and lone (LAPACK) paths, the guarded one and the forward derivative, against
    numpy in float64."""
    rng = np.random.default_rng(10 + n)
    C = _spd(rng, 3, n, 5.0 * n)
    G = rng.normal(size=(3, n, n)) * 0.5
    Pm = G @ G.transpose(0, 2, 1)  # C - P stays positive definite (C's shift dominates)
    d = rng.uniform(0.5, 2.0, size=(3, n))
    md = np.array([1.0, 2.0, 3.0])
    jit = 1e-3
    R = C - Pm + d[:, :, None] * np.eye(n)
    ref = np.linalg.inv(R + jit * md[:, None, None] * np.eye(n))
    atol = F64_RTOL * np.abs(ref).max()
    with jax.enable_x64(True):
        Cj, Pj, dj, mj = (jnp.asarray(x) for x in (C, Pm, d, md))
        got = gpu_inverse.batched_spd_inverse(Cj, jit, mj, minus=Pj, diag=dj, interpret=True)
        np.testing.assert_allclose(got, ref, rtol=F64_RTOL, atol=atol)
        xla = jax.vmap(gpu_inverse.reference(jit))(Cj, mj, Pj, dj)
        np.testing.assert_allclose(xla, ref, rtol=F64_RTOL, atol=atol)
        inv = lambda M, m, P, v: linalg.spd_inverse(M, jit, m, minus=P, diag=v)  # noqa: E731
        np.testing.assert_allclose(jax.vmap(inv)(Cj, mj, Pj, dj), ref, rtol=F64_RTOL, atol=atol)
        lone = inv(Cj[0], mj[0], Pj[0], dj[0])
        np.testing.assert_allclose(lone, ref[0], rtol=F64_RTOL, atol=atol)
        guarded = jax.vmap(
            lambda M, m, P, v: linalg.spd_inverse_guarded(M, jit, m, minus=P, diag=v)
        )(Cj, mj, Pj, dj)
        np.testing.assert_allclose(guarded, ref, rtol=F64_RTOL, atol=atol)
        D = rng.normal(size=(n, n))
        D = jnp.asarray(D + D.T)
        e = jnp.asarray(rng.normal(size=(n,)))
        _, jv = jax.jvp(lambda M, v: inv(M, mj[0], Pj[0], v), (Cj[0], dj[0]), (D, e))
        dR = np.asarray(D) + np.diag(np.asarray(e))
        np.testing.assert_allclose(jv, -ref[0] @ dR @ ref[0], rtol=1e-8, atol=1e-8 * atol)
        with pytest.raises(ValueError, match="minus shape="):
            gpu_inverse.batched_spd_inverse(Cj, jit, mj, minus=Pj[:, :2], interpret=True)
        with pytest.raises(ValueError, match="need mean_diag"):
            linalg.spd_inverse(Cj[0], jit, minus=Pj[0])


def test_guard_retries_with_the_parts():
    """A Schur complement that is not positive definite in float64 (C - P with P > C on one
    direction): the guarded inverse retries with larger terms on the parts and ends finite
    with a positive diagonal, lone and vmapped."""
    n = 10
    C = np.eye(n)
    P = np.zeros((n, n))
    P[-1, -1] = 1.0 + 1e-6  # S = C - P has the eigenvalue -1e-6
    with jax.enable_x64(True):
        args = (jnp.asarray(C), 1e-7, 1.0)
        out = linalg.spd_inverse_guarded(*args, minus=jnp.asarray(P), diag=jnp.zeros(n))
        assert np.all(np.isfinite(out)) and np.all(np.diag(out) > 0)
        for diag in (jnp.zeros(n), None):  # (None: the paper's scheme, build's S for it)
            vm = jax.vmap(
                lambda M, Q, diag=diag: linalg.spd_inverse_guarded(M, 1e-7, 1.0, minus=Q, diag=diag)
            )(jnp.asarray(C)[None].repeat(2, 0), jnp.asarray(P)[None].repeat(2, 0))
            assert np.all(np.isfinite(vm)) and np.all(np.einsum("bii->bi", vm) > 0)
            # the retries' terms: the first try's 1e-7 leaves S_nn = -9e-7, the first retry's
            # 1e-6 on top 1e-7, so X_nn = 1e7 (a term of another size gives another X_nn)
            np.testing.assert_allclose(vm[:, -1, -1], 1e7, rtol=1e-3)


@pytest.mark.parametrize("n,p,chunk", [(10, 5, 8), (56, 92, 8), (56, 92, 16), (64, 33, 32)])
def test_gram_is_formed_in_the_inversion(n, p, chunk):
    """inverse(H + Gᵀ diag(w) G + jitter md I), the interior point's Newton matrix from its
    parts: the kernel (G read in chunks, the last one masked), the library's lone (LAPACK)
    and batched (the CPU's sweep) paths and the forward derivative in G, w and H, against
    numpy in float64; the shapes and settings it refuses, named."""
    rng = np.random.default_rng(100 + n + p)
    H = _spd(rng, 3, n, 1.0)
    G = rng.normal(size=(3, p, n))
    w = 10.0 ** rng.uniform(-2.0, 1.0, size=(3, p))  # the interior point's z / s spread
    md = np.array([1.0, 2.0, 3.0])
    jit = 1e-3
    R = H + np.einsum("bpi,bp,bpj->bij", G, w, G)
    ref = np.linalg.inv(R + jit * md[:, None, None] * np.eye(n))
    atol = F64_RTOL * np.abs(ref).max()
    with jax.enable_x64(True):
        Hj, Gj, wj, mj = (jnp.asarray(x) for x in (H, G, w, md))
        got = gpu_inverse.batched_spd_inverse(
            Hj, jit, mj, gram=(Gj, wj), gram_chunk=chunk, interpret=True
        )
        np.testing.assert_allclose(got, ref, rtol=F64_RTOL, atol=atol)
        inv = lambda M, m, G, v: linalg.spd_inverse(M, jit, m, gram=(G, v))  # noqa: E731
        np.testing.assert_allclose(jax.vmap(inv)(Hj, mj, Gj, wj), ref, rtol=F64_RTOL, atol=atol)
        np.testing.assert_allclose(inv(Hj[0], mj[0], Gj[0], wj[0]), ref[0], rtol=F64_RTOL,
                                   atol=atol)  # fmt: skip
        D, e = jnp.asarray(rng.normal(size=(p, n))), jnp.asarray(rng.normal(size=(p,)))
        E = rng.normal(size=(n, n))
        E = jnp.asarray(E + E.T)
        _, jv = jax.jvp(lambda M, G, v: inv(M, mj[0], G, v), (Hj[0], Gj[0], wj[0]), (E, D, e))
        W, G0 = np.diag(w[0]), G[0]
        dR = np.asarray(E) + D.T @ W @ G0 + G0.T @ W @ D + G0.T @ np.diag(np.asarray(e)) @ G0
        np.testing.assert_allclose(jv, -ref[0] @ dR @ ref[0], rtol=1e-8, atol=1e-8 * atol)
        with pytest.raises(ValueError, match="gram shapes"):
            gpu_inverse.batched_spd_inverse(Hj, jit, mj, gram=(Gj, wj[:, :2]), interpret=True)
        with pytest.raises(ValueError, match="gram_chunk=12"):
            gpu_inverse.batched_spd_inverse(Hj, jit, mj, gram=(Gj, wj), gram_chunk=12)
        with pytest.raises(ValueError, match="need mean_diag"):
            linalg.spd_inverse(Hj[0], jit, gram=(Gj[0], wj[0]))
    two = jnp.broadcast_to(jnp.eye(40), (2, 40, 40))  # held in two blocks (32, 8)
    with pytest.raises(ValueError, match="one tile allowed"):
        gpu_inverse.batched_spd_inverse(two, jit, jnp.ones(2), gram=(jnp.ones((2, 3, 40)),
                                                                     jnp.ones((2, 3))))  # fmt: skip


def test_gram_in_the_kernel_on_a_gpu_by_the_environment(monkeypatch):
    """Lowered for CUDA, a vmapped spd_inverse with ``gram`` forms Gᵀ diag(w) G inside the
    kernel by default (no dot_general outside it), by XLA (a dot_general) before the kernel
    with ``JAXDMPC_GRAM_IN_KERNEL=0``; in two blocks (n = 40) by XLA either way; a bad value
    is named."""

    def lowered(n):  # a new jit each time: the variable is read when a program is traced
        fn = jax.jit(jax.vmap(lambda H, G, w, m: linalg.spd_inverse(H, mean_diag=m, gram=(G, w))))
        args = (jnp.broadcast_to(jnp.eye(n), (4, n, n)), jnp.ones((4, 92, n)), jnp.ones((4, 92)),
                jnp.ones((4,)))  # fmt: skip
        return _lower_for_h100(fn, *args)

    monkeypatch.delenv(linalg.GRAM_IN_KERNEL_ENV, raising=False)
    assert linalg.gram_in_kernel()
    text = lowered(56)
    assert "__gpu$xla.gpu.triton" in text and "stablehlo.dot_general" not in text
    assert "stablehlo.dot_general" in lowered(40)
    monkeypatch.setenv(linalg.GRAM_IN_KERNEL_ENV, "0")
    text = lowered(56)
    assert "__gpu$xla.gpu.triton" in text and "stablehlo.dot_general" in text
    # formed by XLA, the product is true float32 even where the batching rule runs after the
    # caller's true_float32 (a vmap of a jit), not TF32

    def inverse(H, G, w, m):
        return linalg.spd_inverse(H, mean_diag=m, gram=(G, w))

    one = jax.jit(linalg.true_float32(inverse))
    args = (jnp.broadcast_to(jnp.eye(56), (4, 56, 56)), jnp.ones((4, 92, 56)),
            jnp.ones((4, 92)), jnp.ones((4,)))  # fmt: skip
    dots = [ln for ln in _lower_for_h100(jax.jit(jax.vmap(one)), *args).splitlines()
            if "stablehlo.dot_general" in ln]  # fmt: skip
    assert dots and all("HIGHEST, HIGHEST" in ln for ln in dots), dots
    monkeypatch.setenv(linalg.GRAM_IN_KERNEL_ENV, "yes")
    with pytest.raises(ValueError, match="JAXDMPC_GRAM_IN_KERNEL='yes'"):
        lowered(56)
