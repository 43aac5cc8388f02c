"""The null-space interior-point QP solver (jaxdmpc.ipqp) against quadprog, alone and as the
whole-body QP's ``solver="nullspace"``."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from known_problems import kernel_inverse, random_qp

from jaxdmpc import ipqp, wbc
from jaxdmpc.benchmarks.states import standing_wbc_inputs
from jaxdmpc.errors import ConfigError

# Random QPs, float64, 30 iterations, error relative to max(1, |x_ref|_inf): not machine
# precision everywhere, by design: s and z are floored at ipqp.FLOOR = 3.5e-4 (the float32
# tuning) at each iteration, so an active constraint whose multiplier is below the floor
# keeps a slack ~1e-5 and x stays ~1e-7 off (measured: 1e-7 on seed 11, whose smallest
# active multiplier is 3.2e-4; 1e-14 on the other eleven). 1e-6 leaves a margin of 10.
F64_TOL = 1e-6
# The same QPs cast to float32, 12 iterations (the controller's setting), against quadprog
# on the float64 data: float32 rounding of the data and of the iterates, amplified by the
# conditioning. Measured max 1e-6 over the twelve; 2e-5 leaves a margin of 20.
F32_TOL = 2e-5
# Whole-body QP of the standing iCub (float32, 12 iterations) against quadprog's float64
# active set: the QP_TOL of tests/test_closed_loop.py (2e-3 on the O(1) scaled variables),
# here relative to the largest joint acceleration, since the profile's QP is near-static
# (|qdd| 5e-3: an absolute 2e-3 would pass a zero answer). Measured (ip, qpax): profile
# 1.5e-6, 1.5e-8 of 1.07e-5 allowed; 1 cm CoM offset 3.4e-5, 3.3e-5 of 2.4e-3 allowed.
# Between the two solvers: qdd the same; torques QP_TOL of the largest torque (measured
# 5.5e-5 and 1.2e-3 N m of 2.1e-2 and 3.2e-2).
QP_TOL = 2e-3
Z_C = 0.53

SIZES = [(20, 5, 30), (40, 12, 60), (60, 18, 90), (74, 18, 92)]  # (n, m, p); 74: the WBC's
CASES = [(seed, *SIZES[seed % 4]) for seed in range(12)]


def _active(qp: wbc.QP, x: np.ndarray) -> int:
    return int(np.sum(np.asarray(qp.G) @ x >= np.asarray(qp.h) - 1e-9))


_solve = jax.jit(ipqp.solve_qp, static_argnames=("iters", "factor"))


def _error(qp: wbc.QP, x: np.ndarray, x_ref: np.ndarray) -> float:
    return float(np.max(np.abs(x - x_ref)) / max(1.0, np.max(np.abs(x_ref))))


@pytest.mark.timeout(300)
@pytest.mark.parametrize("factor", ["auto", "inverse"])  # auto: Cholesky on the CPU
@pytest.mark.parametrize("seed, n, m, p", CASES)
def test_random_qp_float64(seed, n, m, p, factor):
    # float64 so that quadprog's float64 solution is reachable (not float32 rounding); the
    # explicit inverse's Tikhonov term changes the Newton steps, not the fixed point (measured
    # max error 1.0e-7 over the twelve both ways)
    qp = random_qp(seed, n, m, p)
    x_ref = wbc.solve_reference(qp)
    assert _active(qp, x_ref) >= 5  # the inequalities matter: not an equality-only QP
    with jax.enable_x64(True):
        r = _solve(*(jnp.asarray(a, jnp.float64) for a in qp), iters=30, factor=factor)
        assert r.x.dtype == jnp.float64
        res = float(wbc.kkt_residual(wbc.QP(*(jnp.asarray(a) for a in qp)), *r[:4]))
    x = np.asarray(r.x)
    assert int(r.iterations) == 30 and r.iterations.dtype == jnp.int32
    assert _error(qp, x, x_ref) < F64_TOL
    assert res < 1e-4  # the wbc's convergence tolerance
    # s is the QP's slack h - Gx, up to the floor: at an active constraint the last step
    # (0.99 of the way to the boundary) leaves it at 0.01 FLOOR = 3.5e-6
    np.testing.assert_allclose(np.asarray(r.s), qp.h - qp.G @ x, atol=2e-2 * ipqp.FLOOR)
    assert np.all(np.asarray(r.z) >= 0)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("seed, n, m, p", CASES)
def test_random_qp_float32(seed, n, m, p):
    qp = random_qp(seed, n, m, p)
    x_ref = wbc.solve_reference(qp)
    r = _solve(*(jnp.asarray(a, jnp.float32) for a in qp), iters=12)
    assert r.x.dtype == jnp.float32 and int(r.iterations) == 12
    assert _error(qp, np.asarray(r.x, np.float64), x_ref) < F32_TOL


def test_too_few_iterations_are_inaccurate():
    """The tolerance above is not loose enough to pass anything: 2 iterations fail it."""
    qp = random_qp(1, *SIZES[1])
    r = _solve(*(jnp.asarray(a, jnp.float32) for a in qp), iters=2)
    assert _error(qp, np.asarray(r.x, np.float64), wbc.solve_reference(qp)) > 100 * F32_TOL


def test_vmap_traces():
    """vmap-able (lowered only: batched LAPACK on the 2-core CPU may deadlock, batching.py)."""
    qps = [random_qp(s, *SIZES[0]) for s in (0, 4)]
    batch = [jnp.asarray(np.stack(a), jnp.float32) for a in zip(*qps, strict=True)]
    fn = jax.jit(jax.vmap(lambda *a: ipqp.solve_qp(*a, iters=3)))
    out = jax.eval_shape(fn, *batch)
    assert out.x.shape == (2, 20) and out.z.shape == (2, 30) and out.y.shape == (2, 5)
    assert out.iterations.shape == (2,)
    fn.lower(*batch)


# --- the whole-body QP -------------------------------------------------------------------


@pytest.fixture(scope="module")
def standing():
    """The standing iCub's first whole-body QP (the stage profile's, benchmarks.states)."""
    robot, _, meas, tgt, q_post = standing_wbc_inputs(wbc.WBCConfig())
    return robot, meas, tgt, q_post


@pytest.mark.timeout(420)  # the fixture: initial_data compiles ~70 s, measure ~40 s
@pytest.mark.parametrize("com_offset", [0.0, 0.01])  # m, forward and sideways
def test_wbc_nullspace_matches_qpax_and_quadprog(standing, com_offset):
    robot, meas, tgt, q_post = standing
    com = np.asarray(tgt.com).copy()
    com[0, :2] += com_offset
    tgt = tgt._replace(com=jnp.asarray(com))
    idx, mu = robot.idx, jnp.asarray(0.5, jnp.float32)
    cfg = wbc.WBCConfig()
    with jax.numpy_rank_promotion("allow"):
        qp, mask, _ = wbc.build_qp(cfg, idx, meas, tgt, q_post, mu)
        res_ip = wbc.solve(dataclasses.replace(cfg, solver="nullspace"), idx, meas, tgt, q_post, mu)
        res_qpax = wbc.solve(dataclasses.replace(cfg, solver="qpax"), idx, meas, tgt, q_post, mu)
    assert int(np.asarray(mask).sum()) == 2  # double support
    qdd_ref = wbc.solve_reference(qp)[: idx.nv]
    scale = float(np.max(np.abs(qdd_ref)))
    assert scale > (1e-3 if com_offset == 0 else 0.5)  # the offset drives the CoM
    for res in (res_ip, res_qpax):
        assert bool(res.converged) and bool(res.finite) and int(res.iterations) == cfg.max_iter
        np.testing.assert_allclose(res.qdd, qdd_ref, atol=QP_TOL * scale, rtol=0)
    np.testing.assert_allclose(res_ip.qdd, res_qpax.qdd, atol=QP_TOL * scale, rtol=0)
    tau_scale = float(np.max(np.abs(res_qpax.tau)))
    assert tau_scale > 1.0  # N m: the legs hold the robot up
    np.testing.assert_allclose(res_ip.tau, res_qpax.tau, atol=QP_TOL * tau_scale, rtol=0)


def test_wbc_solver_validated():
    assert wbc.WBCConfig().solver == "nullspace"  # the default since the CPU measurement
    assert wbc.WBCConfig(solver="qpax").solver == "qpax"
    for bad in ("bogus", "QPAX", 3, None):
        with pytest.raises(ConfigError) as info:
            wbc.WBCConfig(solver=bad)
        assert info.value.field == "wbc.solver" and "wbc.solver" in str(info.value)
        assert "nullspace" in info.value.allowed


# --- the Newton matrices' factorisation (wbc.factor, linalg.FACTORS) -------------------


def test_auto_factor_is_the_cholesky_path_on_the_cpu():
    """``factor="auto"`` (the default) runs LAPACK's Cholesky on the CPU: the iterates are those
    of ``"cholesky"`` to the bit, so CPU results did not move with the GPU's inverse path."""
    qp = [jnp.asarray(a, jnp.float32) for a in random_qp(3, *SIZES[3])]
    auto = jax.jit(ipqp.solve_qp)(*qp)
    chol = jax.jit(lambda *a: ipqp.solve_qp(*a, factor="cholesky"))(*qp)
    for a, b in zip(auto, chol, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("inverse", ["library", "gpu kernel"])
@pytest.mark.parametrize("seed", [1, 3, 7, 11])
def test_random_qp_float32_by_the_explicit_inverse(seed, inverse, monkeypatch):
    """``factor="inverse"`` (a GPU's path under "auto"): each Newton system solved by the
    explicit inverse, a product a right-hand side, reaches quadprog within the Cholesky path's
    F32_TOL (measured max over these four: the library's inverse 4.8e-7, the kernel's 6.6e-7,
    Cholesky 6.6e-7). "gpu kernel": the inverse by the Pallas kernel's own code in Pallas'
    interpreter (its order of operations, not a GPU's rounding), at the whole-body QP's
    sizes (seeds 3, 7, 11: 74 variables, 56 on the null space: the kernel's 64 x 64 tile)."""
    from jaxdmpc import linalg

    if inverse == "gpu kernel":
        monkeypatch.setattr(linalg, "spd_inverse", kernel_inverse)
    qp = random_qp(seed, *SIZES[seed % 4])
    r = jax.jit(lambda *a: ipqp.solve_qp(*a, factor="inverse"))(
        *(jnp.asarray(a, jnp.float32) for a in qp)
    )
    assert _error(qp, np.asarray(r.x, np.float64), wbc.solve_reference(qp)) < F32_TOL


def test_the_explicit_inverse_has_no_batched_cholesky():
    """Under ``vmap`` ``factor="inverse"`` factors nothing: on the CPU its inverses are the
    sweep (plain XLA), not LAPACK's batched Cholesky (potrf), which ``"cholesky"`` calls.
    Lowered only: the null space's two small triangular solves stay batched LAPACK calls
    (the deadlock of batching.py), as in test_vmap_traces."""
    qps = [random_qp(s, *SIZES[0]) for s in (0, 4)]
    batch = [jnp.asarray(np.stack(a), jnp.float32) for a in zip(*qps, strict=True)]

    def text(factor):
        fn = jax.jit(jax.vmap(lambda *a: ipqp.solve_qp(*a, iters=3, factor=factor)))
        return fn.lower(*batch).as_text().lower()

    assert "potrf" in text("cholesky")
    assert "potrf" not in text("inverse")


def test_batched_inverse_factor_solves_as_unbatched():
    """``linalg.spd_factor(K, "inverse")`` under ``vmap`` on the CPU (the sweep: plain XLA, no
    LAPACK call, so safe to run batched here) solves as the unbatched factor (LAPACK's
    Cholesky inverse) and as ``"cholesky"`` do, within float32 rounding of matrices of
    condition 730 and 800 (measured, relative to max |x|: 2.0e-5 from float64's solution,
    8.2e-6 from the unbatched inverse's, 2.0e-5 from Cholesky's; 1e-4 allowed, eps times
    the condition number with a margin)."""
    from jaxdmpc import linalg

    rng = np.random.default_rng(0)
    W = rng.standard_normal((2, 56, 56))
    K = jnp.asarray(W @ np.swapaxes(W, 1, 2) / 56 + 0.005 * np.eye(56), jnp.float32)
    r = jnp.asarray(rng.standard_normal((2, 56)), jnp.float32)

    def solve(how):
        return lambda K, r: linalg.spd_factor_solve(linalg.spd_factor(K, how), r, how)

    batched = jax.jit(jax.vmap(solve("inverse")))
    assert "lapack" not in batched.lower(K, r).as_text().lower()
    xb = np.asarray(batched(K, r))
    x64 = np.linalg.solve(np.asarray(K, np.float64), np.asarray(r, np.float64)[..., None])[..., 0]
    for k in range(2):
        for how in ("inverse", "cholesky"):
            x1 = np.asarray(jax.jit(solve(how))(K[k], r[k]))
            assert np.max(np.abs(xb[k] - x1)) <= 1e-4 * np.max(np.abs(x64[k])), how
        assert np.max(np.abs(xb[k] - x64[k])) <= 1e-4 * np.max(np.abs(x64[k]))


def test_factor_validated():
    from jaxdmpc import linalg

    assert wbc.WBCConfig().factor == "auto"
    assert linalg.resolved_factor("auto") == "cholesky"  # what the CPU runs (the records' field)
    assert linalg.resolved_factor("inverse") == "inverse"
    with pytest.raises(ConfigError, match=r"wbc\.factor = 'lu' is invalid: one of 'auto'"):
        wbc.WBCConfig(factor="lu")
    qp = [jnp.asarray(a, jnp.float32) for a in random_qp(0, *SIZES[0])]
    with pytest.raises(ConfigError, match=r"factor = 'qr' is invalid"):
        ipqp.solve_qp(*qp, factor="qr")


# --- the residuals carried through the iterations (ipqp.RESIDUALS) ---------------------

# "tracked" (the default) and "formed" take the same Newton steps; they differ by float32
# rounding in the residuals (t = Gr u - hr carried as t + a Gr du, against Gr u formed).
# Measured, the four seeds below at 3 and 12 iterations, relative to max(1, |.|_inf): x at
# most 1.6e-6, s 3.6e-6, z 4.1e-6 (seed 3, 3 iterations); 1e-4 leaves a margin of 24.
RESIDUALS_TOL = 1e-4


@pytest.mark.parametrize("iters", [3, 12])
@pytest.mark.parametrize("seed", [1, 3, 7, 11])
def test_tracked_residuals_take_the_formed_steps(seed, iters):
    """``residuals="tracked"`` (the primal residual carried, the dual residual's Grᵀz folded
    into the Newton right-hand side: two products over Gr fewer an iteration) reproduces the
    reference ``"formed"`` iterate by iterate, not only at convergence (3 iterations), and both
    reach quadprog within F32_TOL at 12."""
    qp = random_qp(seed, *SIZES[seed % 4])
    args = [jnp.asarray(a, jnp.float32) for a in qp]
    run = {
        r: jax.jit(lambda *a, r=r: ipqp.solve_qp(*a, iters=iters, residuals=r))(*args)
        for r in ipqp.RESIDUALS
    }
    t, f = run["tracked"], run["formed"]
    scale = max(1.0, float(np.max(np.abs(f.x))))
    assert float(np.max(np.abs(t.x - f.x))) / scale < RESIDUALS_TOL
    for a, b in ((t.s, f.s), (t.z, f.z)):
        assert float(np.max(np.abs(a - b))) / max(1.0, float(np.max(np.abs(b)))) < RESIDUALS_TOL
    if iters == 12:
        x_ref = wbc.solve_reference(qp)
        for r in (t, f):
            assert _error(qp, np.asarray(r.x, np.float64), x_ref) < F32_TOL


def test_tracked_residuals_have_two_products_fewer_an_iteration():
    """The lever itself: the loop body of ``"tracked"`` lowers two ``dot_general`` fewer than
    ``"formed"``'s (Gr u and Grᵀ z, each a read of the 92 x 56 Gr on a GPU)."""
    qp = [jnp.asarray(a, jnp.float32) for a in random_qp(3, *SIZES[3])]

    def body_dots(r):
        text = jax.jit(lambda *a: ipqp.solve_qp(*a, iters=3, residuals=r)).lower(*qp).as_text()
        body = text[text.index("stablehlo.while") :]
        return body.count("stablehlo.dot_general")

    assert body_dots("formed") - body_dots("tracked") == 2


def test_residuals_validated():
    qp = [jnp.asarray(a, jnp.float32) for a in random_qp(0, *SIZES[0])]
    with pytest.raises(ConfigError, match=r"residuals = 'direct' is invalid: one of 'tracked'"):
        ipqp.solve_qp(*qp, residuals="direct")
