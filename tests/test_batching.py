"""The CPU guard against the batched-LAPACK deadlock: chunked vmap equals vmap, under a timeout."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdmpc as jd
from jaxdmpc.batching import CPU_CHUNK, chunked_vmap
from jaxdmpc.benchmarks.states import random_pushed_problems
from jaxdmpc.errors import ConfigError


def test_chunked_vmap_pads_and_matches_vmap():
    f = lambda x: jnp.linalg.cholesky(x @ x.T + 3 * jnp.eye(3))  # noqa: E731
    xs = jnp.asarray(np.random.default_rng(0).normal(size=(21, 3, 3)), jnp.float32)
    # the same program on each chunk: bitwise equal (measured), not merely close
    np.testing.assert_array_equal(jax.jit(chunked_vmap(f, 8))(xs), jax.vmap(f)(xs))
    # chunk 1 (the MJX closed loop's on the CPU): lax.map of f itself, no batching rule
    # (bitwise here too, measured); a batch no larger than the chunk: one vmap
    np.testing.assert_array_equal(jax.jit(chunked_vmap(f, 1))(xs), jax.vmap(f)(xs))
    np.testing.assert_array_equal(jax.jit(chunked_vmap(f, 32))(xs), jax.vmap(f)(xs))


@pytest.mark.parametrize("chunk", [0, -4, 2.0, True, "16"])
def test_a_bad_chunk_names_the_field(chunk):
    with pytest.raises(ConfigError, match="chunk") as info:
        chunked_vmap(jnp.sin, chunk)
    assert info.value.value is chunk and "integer >= 1" in info.value.allowed


@pytest.mark.timeout(300)
def test_batch_of_64_dmpc_solves_completes_on_cpu():
    """64 > CPU_CHUNK solves (the size at which the unguarded vmap hung) finish in time."""
    cfg = jd.DMPCConfig()
    batch = random_pushed_problems(cfg, 64)
    sols = jax.jit(chunked_vmap(lambda p: jd.solve(cfg, p), CPU_CHUNK))(batch)
    assert sols.U.shape == (64, cfg.n_preview, 2) and bool(jnp.all(jnp.isfinite(sols.U)))
    assert bool(jnp.all(sols.flags.converged))
    one = jd.solve_jit(cfg, jax.tree.map(lambda x: x[37], batch))
    # both converged to the same optimum; float32 iterates agree to the solver's tolerance
    np.testing.assert_allclose(sols.cost[37], one.cost, rtol=1e-4)


def test_spd_inverse_matches_numpy_and_has_no_lapack_call():
    from jaxdmpc.linalg import spd_inverse

    rng = np.random.default_rng(1)
    A = rng.normal(size=(40, 40))
    A = A @ A.T + 0.1 * np.eye(40)
    with jax.enable_x64(True):
        X = np.asarray(spd_inverse(jnp.asarray(A), jitter=0.0))
        np.testing.assert_allclose(X @ A, np.eye(40), atol=1e-10)
        two = jnp.asarray(np.stack([A, 2 * A]))
        Xb = np.asarray(jax.vmap(spd_inverse, in_axes=(0, None))(two, 0.0))
        np.testing.assert_allclose(Xb[0] @ A, np.eye(40), atol=1e-10)
        np.testing.assert_allclose(Xb[1] @ (2 * A), np.eye(40), atol=1e-10)
    hlo = jax.jit(jax.vmap(spd_inverse)).lower(jnp.zeros((4, 8, 8))).as_text()
    assert "custom_call" not in hlo  # the batched-LAPACK deadlock cannot happen here
    # nested vmap, and a vmap whose matrix is not batched (the rule keeps it unbatched)
    hlo = jax.jit(jax.vmap(jax.vmap(spd_inverse))).lower(jnp.zeros((2, 3, 8, 8))).as_text()
    assert "custom_call" not in hlo
    f = jax.vmap(lambda s, M: s * spd_inverse(M), in_axes=(0, None))
    out = f(jnp.arange(1.0, 4.0), jnp.asarray(A[:8, :8] + 40 * np.eye(8), jnp.float32))
    ref = 3 * np.linalg.inv(A[:8, :8] + 40 * np.eye(8))
    # float32 inverse of a condition-2.2 matrix: measured 8.6e-7 relative (7 ulps); 1e-5
    np.testing.assert_allclose(out[2], ref, rtol=1e-5, atol=0)


def test_spd_inverse_derivatives_match_finite_differences():
    """Forward and reverse mode, lone and vmapped (custom_vmap alone has no reverse mode)."""
    from jaxdmpc.linalg import spd_inverse

    rng = np.random.default_rng(4)
    B = rng.normal(size=(6, 6))
    with jax.enable_x64(True):
        A = jnp.asarray(B @ B.T + 6 * np.eye(6))
        W = jnp.asarray(rng.normal(size=(6, 6)))
        f = lambda M: jnp.sum(W * spd_inverse(M))  # noqa: E731
        g = np.asarray(jax.grad(f)(A))
        D = jnp.asarray(rng.normal(size=(6, 6)))
        eps = 1e-6  # central differences in float64: error ~eps^2, far below the 1e-7 tolerance
        fd = (f(A + eps * D) - f(A - eps * D)) / (2 * eps)
        np.testing.assert_allclose(np.sum(g * np.asarray(D)), fd, rtol=1e-7)
        _, jv = jax.jvp(f, (A,), (D,))
        np.testing.assert_allclose(jv, fd, rtol=1e-7)
        gb = jax.vmap(jax.grad(f))(jnp.stack([A, 2 * A]))
        np.testing.assert_allclose(gb[0], g, rtol=1e-9, atol=1e-12)


def test_spd_inverse_alone_takes_lapack_cholesky():
    """A lone (unbatched) inverse is one Cholesky call, and agrees with the sweep."""
    from jaxdmpc.linalg import spd_inverse, sweep_inverse

    rng = np.random.default_rng(2)
    A = rng.normal(size=(12, 12))
    A = jnp.asarray(A @ A.T + np.eye(12), jnp.float32)
    hlo = jax.jit(spd_inverse).lower(A).as_text()
    assert "custom_call" in hlo and "potrf" in hlo.lower()
    # float32, condition number ~1e3: both inverses agree to a few ulps of 1e3
    np.testing.assert_allclose(spd_inverse(A), sweep_inverse(A), rtol=1e-3, atol=1e-5)


def test_dmpc_solve_has_no_lapack_custom_calls():
    cfg = jd.DMPCConfig(max_iter=5)
    batch = random_pushed_problems(cfg, 4)
    hlo = jax.jit(jax.vmap(lambda p: jd.solve(cfg, p).U)).lower(batch).as_text()
    assert "lapack" not in hlo.lower() and "cusolver" not in hlo.lower()


def _dot_precisions(hlo: str) -> list[str]:
    """The precision attribute of every dot in a lowered StableHLO text."""
    lines = [ln for ln in hlo.splitlines() if "stablehlo.dot" in ln]
    assert lines, "no matrix product in the program"
    return [ln.split("precision = [", 1)[1].split("]", 1)[0] if "precision" in ln else "none"
            for ln in lines]  # fmt: skip


def test_dmpc_solve_multiplies_in_true_float32_by_default():
    # JAX's default lets a GPU run float32 products on TF32 (10-bit mantissa), which broke
    # the closed loop's QP on an H100 (jaxdmpc.linalg.true_float32); the lowered program must
    # say HIGHEST on every product, lone and vmapped, whatever the backend of the test.
    cfg = jd.DMPCConfig(max_iter=3)
    batch = random_pushed_problems(cfg, 2)
    p0 = jax.tree.map(lambda x: x[0], batch)
    for hlo in (
        jax.jit(lambda p: jd.solve(cfg, p).U).lower(p0).as_text(),
        jax.jit(jax.vmap(lambda p: jd.solve(cfg, p).U)).lower(batch).as_text(),
    ):
        assert set(_dot_precisions(hlo)) == {"HIGHEST, HIGHEST"}


def test_batched_inverse_takes_cholesky_off_the_cpu(monkeypatch):
    # The deadlock is the CPU's: lowered for a GPU with JAXDMPC_GPU_INVERSE=cusolver, the
    # vmapped inverse is one batched Cholesky (cuSOLVER), not the sweep's loop of n
    # full-matrix updates; for the CPU, the sweep and no LAPACK call. jax.export lowers for a
    # platform this machine lacks. (The GPU's default, the Pallas sweep, is
    # tests/test_gpu_inverse.py's: export refuses its custom call.)
    from jax import export

    from jaxdmpc.linalg import GPU_INVERSE_ENV, spd_inverse

    monkeypatch.setenv(GPU_INVERSE_ENV, "cusolver")

    A = jnp.broadcast_to(2.0 * jnp.eye(8), (4, 8, 8))
    f = jax.jit(jax.vmap(spd_inverse))
    gpu = export.export(f, platforms=["cuda"])(A).mlir_module()
    cpu = export.export(f, platforms=["cpu"])(A).mlir_module()
    assert "cusolver_potrf" in gpu and "stablehlo.while" not in gpu
    assert "custom_call" not in cpu and "stablehlo.while" in cpu


# float64 inverses of condition-~1e3 matrices against numpy's: rounding of ~1e3 eps
GIVEN_RTOL = 1e-10


def test_spd_inverse_with_a_given_mean_diagonal(monkeypatch):
    """``mean_diag``: the inverse of M + jitter mean_diag I, lone, vmapped (the CPU's sweep)
    and guarded; lowered for a GPU with JAXDMPC_GPU_INVERSE=cusolver, the batched potrf reads
    M as it is (no transpose pass of a symmetrisation before it, no trace reduction), for the
    CPU still no LAPACK call."""
    from jax import export

    from jaxdmpc.linalg import GPU_INVERSE_ENV, spd_inverse, spd_inverse_guarded

    monkeypatch.setenv(GPU_INVERSE_ENV, "cusolver")

    rng = np.random.default_rng(5)
    G = rng.normal(size=(2, 10, 10))
    Ms = G @ G.transpose(0, 2, 1) + np.eye(10)
    md = np.array([3.0, 0.5])
    jit = 1e-3  # large enough that a term left out or doubled fails the check
    with jax.enable_x64(True):
        ref = np.linalg.inv(Ms + jit * md[:, None, None] * np.eye(10))
        lone = np.asarray(spd_inverse(jnp.asarray(Ms[0]), jit, md[0]))
        np.testing.assert_allclose(lone, ref[0], rtol=GIVEN_RTOL, atol=0)
        f = jax.vmap(lambda M, m: spd_inverse(M, jit, m))
        np.testing.assert_allclose(f(jnp.asarray(Ms), jnp.asarray(md)), ref, rtol=GIVEN_RTOL)
        g = jax.vmap(lambda M, m: spd_inverse_guarded(M, jit, m))
        np.testing.assert_allclose(g(jnp.asarray(Ms), jnp.asarray(md)), ref, rtol=GIVEN_RTOL)
        # forward mode through the given path (the guarded inverse is forward-differentiable)
        D = jnp.asarray(rng.normal(size=(10, 10)))
        D = D + D.T
        _, jv = jax.jvp(lambda M: spd_inverse(M, jit, md[0]), (jnp.asarray(Ms[0]),), (D,))
        np.testing.assert_allclose(jv, -ref[0] @ np.asarray(D) @ ref[0], rtol=GIVEN_RTOL)
        # a matrix that is not positive definite in float64 is retried with larger terms
        bad = np.diag(np.r_[np.ones(9), -1e-6])
        out = np.asarray(spd_inverse_guarded(jnp.asarray(bad), 1e-7, 1.0))
        assert np.all(np.isfinite(out)) and np.all(np.diag(out) > 0)
    A = jnp.broadcast_to(2.0 * jnp.eye(8), (4, 8, 8))
    h = jax.jit(jax.vmap(lambda M: spd_inverse(M, mean_diag=2.0)))
    gpu = export.export(h, platforms=["cuda"])(A).mlir_module()
    cpu = export.export(h, platforms=["cpu"])(A).mlir_module()
    assert "cusolver_potrf" in gpu and "stablehlo.transpose" not in gpu.split("cusolver_potrf")[0]
    assert "custom_call" not in cpu and "stablehlo.while" in cpu
