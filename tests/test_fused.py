"""The fused DMPC kernel (jaxdmpc.fused) against the library's solve and the centralized optimum.

The kernel's per-instance code runs here two ways: vmapped by XLA (``method="xla"``, quick) and
as the Pallas kernel itself in interpret mode (slow: two instances). Its Triton lowering for a
GPU is checked without a GPU (``lowering_platforms=("cuda",)``); its compile and speed need
the GPU (``experiments/gpu_session.sh solver_fused``).
"""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from known_problems import PUSHES, walking_problem

import jaxdmpc as jd
from jaxdmpc import centralized, fused
from jaxdmpc import dual_decomposition as dd
from jaxdmpc.batching import CPU_CHUNK, chunked_vmap
from jaxdmpc.benchmarks.states import bound_active_problems, random_pushed_problems
from jaxdmpc.errors import ConfigError

# ||U - U*|| / ||U*||, ||V - V*|| / ||V*|| against the float64 optimum: test_dmpc.py's bound
# for the library's float32 solve (the first guess alone is 3.2e-3 to 1.0 off)
TRAJECTORY_RTOL = 1e-3
# against the library's own float32 solve: both stop at the same tolerances (consensus 1e-3,
# stationarity 5e-4), from iterates that differ by float32 rounding (sums in another order)
SOLVE_RTOL = 1e-3
# ... which can move a stopping test by an iteration, or a metric block at most
ITERATION_SLACK = 3
# ... except where either side's line search gave up (a step at float32 resolution: the
# iterate stops where it is, the other side goes on or stops elsewhere). On an AMD EPYC host
# (2026-12-21) 12 of the 72 states had a failed line search on one side or both: there the
# iterations differed by up to 18 (28 against 10) and V by 1.1e-3; on the 60 others by 2 and
# 4.5e-4. (The Intel hosts of earlier runs had none beyond ITERATION_SLACK.)
LS_FAILED_RTOL = 3e-3
CLEAN_SHARE = 0.75  # at least this share of the states without a failed line search
# mean iterations over a batch: the library's solve moves by 0.13 between a vmap of 256
# and chunks of 16 (rounding alone); the miscomputed vmap of the kernel's code had +3.3
MEAN_ITERATION_SLACK = 0.5
COST_RTOL = 1e-4  # (11a) at the two solutions: flat near the optimum
# float64: the same operations in other orders (the library forms S by the Woodbury identity,
# the kernel by the subtraction: equal in exact arithmetic); measured 1.8e-13 after 50
# iterations on the bound-active states, whose S^-1 (condition ~1e9) amplifies rounding the
# most, and 2.4e-13 with the Woodbury form (2026-12-25)
FLOAT64_RTOL = 1e-9


def _stack(ps):
    return jax.tree.map(lambda *x: jnp.stack(x), *ps)


def _rel_rows(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    axes = tuple(range(1, a.ndim))
    return np.sqrt(np.sum((a - b) ** 2, axis=axes) / np.sum(b**2, axis=axes))


@pytest.fixture(scope="module")
def cfg():
    return jd.DMPCConfig()


@pytest.fixture(scope="module")
def pushed(cfg):
    names = list(PUSHES)
    return names, _stack([walking_problem(cfg, PUSHES[n]) for n in names])


@pytest.fixture(scope="module")
def fused_xla(cfg):
    return jax.jit(lambda b, a=None: fused.solve_batch(cfg, b, active=a, method="xla"))


def test_fused_reaches_the_centralized_optimum(cfg, pushed, fused_xla):
    names, batch = pushed
    sol = fused_xla(batch)
    assert sol.log is None
    with jax.enable_x64(True):
        for i, name in enumerate(names):
            p64 = walking_problem(cfg, PUSHES[name], jnp.float64)
            ref = centralized.solve_jit(cfg, p64, "11a", 200)
            assert bool(ref.converged), name
            U_ref, V_ref = np.asarray(ref.U), np.asarray(ref.V)
            rel_u = _rel_rows(sol.U[i][None], U_ref[None])[0]
            rel_v = _rel_rows(sol.V[i][None], V_ref[None])[0]
            assert rel_u <= TRAJECTORY_RTOL and rel_v <= TRAJECTORY_RTOL, (name, rel_u, rel_v)
    assert np.all(np.asarray(sol.flags.converged)), names
    assert not np.any(np.asarray(sol.flags.nonfinite))


def test_fused_matches_the_library_solve(cfg, fused_xla):
    """72 states: above the 64 from which XLA:CPU (jaxlib 0.10.2) miscomputes a plain vmap
    of the kernel's code (experiments/xla_cpu_vmap_bug.py), which the CPU path chunks."""
    batch = random_pushed_problems(cfg, 72, seed=11)
    ref = jax.jit(chunked_vmap(lambda p: dd.solve(cfg, p), CPU_CHUNK))(batch)
    got = fused_xla(batch)
    it_r, it_g = np.asarray(ref.iterations), np.asarray(got.iterations)
    gave_up = np.asarray(ref.flags.line_search_failed) | np.asarray(got.flags.line_search_failed)
    clean = ~gave_up
    assert np.mean(clean) >= CLEAN_SHARE, gave_up
    assert np.max(np.abs(it_r - it_g)[clean]) <= ITERATION_SLACK, (it_r, it_g, gave_up)
    assert np.mean(it_r == it_g) >= 0.5, (it_r, it_g)
    assert abs(np.mean(it_r) - np.mean(it_g)) <= MEAN_ITERATION_SLACK, (it_r.mean(), it_g.mean())
    for f in ("U", "V", "W"):
        rel = _rel_rows(getattr(got, f), getattr(ref, f))
        assert np.max(rel[clean]) <= SOLVE_RTOL, (f, rel, gave_up)
        assert np.max(rel) <= LS_FAILED_RTOL, (f, rel, gave_up)
    # the iterations did something: the first guess is far from the solution
    s0 = jax.vmap(lambda p: dd.init_state(cfg, p))(batch)
    U0 = jax.vmap(lambda p, s: dd.assemble(cfg, p, s)[0])(batch, s0)
    assert np.min(_rel_rows(U0, ref.U)) > 10 * SOLVE_RTOL
    cost_rel = np.abs(np.asarray(got.cost) / np.asarray(ref.cost) - 1)
    assert np.max(cost_rel) <= COST_RTOL, cost_rel
    np.testing.assert_array_equal(np.asarray(got.flags.converged), np.asarray(ref.flags.converged))


def test_fused_is_the_library_solve_in_float64(cfg):
    """The same iterations: in float64 the kernel's code and the library's solve agree to
    rounding after 50 iterations, on the states where constraint (2) binds (two-metric
    steps, guarded inverses) and on pushed ones. (In float32 the bound-active ``dropping``
    state differs: its Schur complement S has a condition number of about 1e9, so the two
    codes' S^-1 differ by 75 % from their summation orders alone (float64: 1.5e-9), and
    neither converges within max_iter.)"""
    with jax.enable_x64(True):
        f64 = jnp.float64
        pushed = random_pushed_problems(cfg, 2, seed=2, dtype=f64)
        states = list(bound_active_problems(cfg, f64).values())
        batch = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), _stack(states), pushed)
        ref = jax.jit(jax.vmap(lambda p: dd.solve(cfg, p)))(batch)
        got = jax.jit(lambda b: fused.solve_batch(cfg, b, method="xla"))(batch)
        assert got.U.dtype == jnp.float64
        np.testing.assert_array_equal(np.asarray(got.iterations), np.asarray(ref.iterations))
        for f in ("U", "V", "W"):
            assert np.max(_rel_rows(getattr(got, f), getattr(ref, f))) <= FLOAT64_RTOL, f


@pytest.mark.parametrize(
    "lam_min, path",
    [(1.0, "first"), (-5e-6, "retry"), (-1.0, "never")],  # SPD; indefinite a little; by far
)
def test_guarded_inverse_is_the_library_guard(cfg, lam_min, path):
    """fused._sym_inverse_guarded on a padded tile is linalg.spd_inverse_guarded on the
    n_b x n_b block, in float64: a first try that succeeds, one that needs two larger
    Tikhonov terms (an eigenvalue of -5e-6 of the mean diagonal: the 1e-7 and 1e-6 retries
    fail, 1e-5 holds), and a matrix no retry makes positive definite (both non-finite)."""
    from jaxdmpc import linalg

    n, P = cfg.n_b, fused.pad_size(cfg.n_b)
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    lam = np.linspace(1.0, 3.0, n)
    lam[0] = lam_min * lam.mean()
    M = (Q * lam) @ Q.T
    with jax.enable_x64(True):
        M64 = jnp.asarray(M, jnp.float64)
        ref = np.asarray(linalg.spd_inverse_guarded(M64))
        first_ok = bool(np.all(np.isfinite(np.asarray(linalg.spd_inverse(M64)))))
        tile = jnp.zeros((P, P), jnp.float64).at[:n, :n].set(M64)
        g = fused._grid(P, cfg.dt, jnp.float64)
        got = np.asarray(jax.jit(lambda t: fused._sym_inverse_guarded(g, t, n))(tile))
    assert not np.any(got[n:, :]) and not np.any(got[:, n:]), "padding stays zero"
    assert first_ok == (path == "first"), "the case takes the path it names"
    if path == "never":
        assert not np.all(np.isfinite(ref)) and not np.all(np.isfinite(got[:n, :n]))
        return
    rel = np.linalg.norm(got[:n, :n] - ref) / np.linalg.norm(ref)
    assert rel <= FLOAT64_RTOL, rel


def test_pallas_kernel_in_interpret_mode_matches(cfg, fused_xla):
    """The kernel itself (masked loads and stores, one program an instance), on the CPU."""
    batch = random_pushed_problems(cfg, 2, seed=5)
    got = jax.jit(lambda b: fused.solve_batch(cfg, b, method="pallas", interpret=True))(batch)
    ref = fused_xla(batch)
    assert np.max(np.abs(np.asarray(got.iterations) - np.asarray(ref.iterations))) <= 1
    for f in ("U", "V", "W"):
        assert np.max(_rel_rows(getattr(got, f), getattr(ref, f))) <= SOLVE_RTOL, f
    # the multipliers come back through the kernel's stores too; a dual quantity the stopping
    # tests do not pin as tightly as U, V: measured 3.4e-4 (phi), 2.9e-4 (theta), ~10x that
    for f in ("phi", "theta"):
        assert np.max(_rel_rows(getattr(got.state, f), getattr(ref.state, f))) <= 3e-3, f


def test_per_instance_solve_under_vmap_is_the_batch_solve(cfg, fused_xla):
    """fused.solve, vmapped (the kernel's grid takes the batch), equals solve_batch."""
    batch = random_pushed_problems(cfg, 3, seed=4)
    ref = fused_xla(batch)
    for method in ("xla", "pallas"):
        got = jax.jit(jax.vmap(lambda p, m=method: fused.solve(cfg, p, method=m)))(batch)
        np.testing.assert_array_equal(np.asarray(got.iterations), np.asarray(ref.iterations))
        assert np.max(_rel_rows(got.U, ref.U)) <= SOLVE_RTOL, method
    one = jax.jit(lambda p: fused.solve(cfg, p, method="xla"))(jax.tree.map(lambda x: x[0], batch))
    assert int(one.iterations) == int(ref.iterations[0])
    assert _rel_rows(one.U[None], ref.U[:1])[0] <= SOLVE_RTOL


def _lower_for_h100(fn, *args) -> str:
    """``fn``'s StableHLO for CUDA, lowered here without a GPU: under an abstract H100 (jax >=
    0.11's Pallas reads the target's compute capability from the device, or from an abstract
    mesh's device; 0.10 lowers without either)."""
    from jax.sharding import AbstractDevice, AbstractMesh, use_abstract_mesh

    h100 = AbstractMesh(
        (), (), abstract_device=AbstractDevice("NVIDIA H100 80GB HBM3", None, "cuda")
    )
    with use_abstract_mesh(h100):
        return fn.trace(*args).lower(lowering_platforms=("cuda",)).as_text()


def test_kernel_lowers_to_triton_without_a_gpu(cfg):
    """Every operation of the kernel has a Triton lowering (no slice, no reverse cumsum, no
    reduce_and, power-of-two shapes): what fails here would fail on the GPU. Checked on jax
    0.10.2 (CI) and 0.11.2 (the GPU machine's)."""
    batch = random_pushed_problems(cfg, 2, seed=5)
    for dot in fused.DOT_PRECISIONS:
        fn = jax.jit(
            lambda b, d=dot: fused.solve_batch(cfg, b, method="pallas", interpret=False, dot=d)
        )
        assert "__gpu$xla.gpu.triton" in _lower_for_h100(fn, batch), dot
    # vmap of the per-instance solve: the batch on the grid's first axis (CUDA caps the
    # second at 65535 programs)
    vm = jax.jit(jax.vmap(lambda p: fused.solve(cfg, p, method="pallas", interpret=False)))
    assert "grid_x = 2 : i32, grid_y = 1" in _lower_for_h100(vm, batch)


def test_inactive_instance_and_warm_start(cfg, fused_xla):
    batch = random_pushed_problems(cfg, 2, seed=9)
    got = fused_xla(batch, jnp.asarray([True, False]))
    its = np.asarray(got.iterations)
    assert its[0] > 0 and its[1] == 0
    # vmapped, as the first guess is computed here (unbatched it takes LAPACK's Cholesky)
    off = jax.jit(jax.vmap(lambda p, a: dd.solve(cfg, p, active=a)))(
        batch, jnp.asarray([True, False])
    )
    # the same first guess: bitwise equal on this VM (2026-12-18); 1e-6 leaves room for
    # another CPU's vector width in the two programs' reductions
    np.testing.assert_allclose(np.asarray(got.U[1]), np.asarray(off.U[1]), rtol=1e-6, atol=0)
    assert not bool(got.flags.converged[1])
    # warm start from the solution: (nearly) nothing left to do
    warm = jax.jit(lambda b, s: fused.solve_batch(cfg, b, init=s, method="xla"))(batch, got.state)
    # measured: 1 iteration warm against 9 cold (an ignored init would repeat the 9)
    assert int(warm.iterations[0]) <= 2, (int(warm.iterations[0]), its[0])
    assert _rel_rows(warm.U[:1], got.U[:1])[0] <= SOLVE_RTOL


def test_nonfinite_problem_is_flagged_not_propagated(cfg, fused_xla):
    batch = random_pushed_problems(cfg, 2, seed=9)
    batch = batch._replace(c0=batch.c0.at[1, 1, 0].set(jnp.nan))
    sol = fused_xla(batch)
    assert bool(sol.flags.nonfinite[1]) and not bool(sol.flags.nonfinite[0])
    assert np.all(np.isfinite(np.asarray(sol.U))) and np.all(np.isfinite(np.asarray(sol.V)))


@pytest.mark.parametrize(
    "field, value",
    [("scheme", "dual"), ("line_search", "parallel"), ("bound_step", "project"),
     ("preconditioner", "none")],
)  # fmt: skip
def test_unsupported_settings_name_the_field(cfg, field, value):
    bad = dataclasses.replace(cfg, **{field: value})
    with pytest.raises(ConfigError, match=f"dmpc.{field}"):
        fused.solve_batch(bad, random_pushed_problems(cfg, 1))
    assert not fused.kernel_supported(bad) and fused.kernel_supported(cfg)
    with pytest.raises(ConfigError, match="method"):
        fused.solve_batch(cfg, random_pushed_problems(cfg, 1), method="cuda")
    with pytest.raises(ConfigError, match="dot"):
        fused.solve_batch(cfg, random_pushed_problems(cfg, 1), dot="bf16")
    if jax.default_backend() != "gpu":
        with pytest.raises(ConfigError, match="'highest' off a GPU"):
            fused.solve_batch(cfg, random_pushed_problems(cfg, 1), dot="tf32x3")
    with pytest.raises(ConfigError, match="num_warps = 3"):
        fused.solve_batch(cfg, random_pushed_problems(cfg, 1), num_warps=3)


def test_bench_kernel_names():
    """``jaxdmpc bench solver --kernels``: fused[:DOT][:WARPS], and the rows' names back."""
    from jaxdmpc.benchmarks.solver import fused_kernel_name, parse_fused_kernel

    for spec, want in [("fused", ("highest", fused.NUM_WARPS)), ("fused:tf32x3", ("tf32x3", 8)),
                       ("fused:highest:4", ("highest", 4)), ("fused:16", ("highest", 16)),
                       ("fused:tf32x3:2", ("tf32x3", 2))]:  # fmt: skip
        assert parse_fused_kernel(spec) == want
        assert parse_fused_kernel(fused_kernel_name(*want)) == want
    assert fused_kernel_name("highest", fused.NUM_WARPS) == "fused"
    for bad in ["fused:3", "fused:bf16", "fused:4:tf32x3", "pallas", "fused:highest:4:1"]:
        with pytest.raises(ConfigError, match=re.escape(f"kernels = '{bad}'")):
            parse_fused_kernel(bad)
