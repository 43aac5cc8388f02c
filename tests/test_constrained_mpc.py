"""The constrained linear MPC (jaxdmpc.baselines.constrained_mpc) against an independent solve
of the same QP: scipy's SLSQP on the support as half-planes (scipy's convex hull of the shrunk
soles' corners), float64. Then the float32 default settings against that optimum, the closed
form where no constraint binds, the exact penalty where none can hold, and its closed
loops."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial import ConvexHull

from jaxdmpc import gait, reduced_sim, support
from jaxdmpc.baselines import constrained_mpc as cm
from jaxdmpc.baselines import linear_mpc
from jaxdmpc.config import config_from_dict
from jaxdmpc.errors import ConfigError, StateError
from jaxdmpc.preview import condensed_maps
from jaxdmpc.problem import DMPCConfig, default_weights

DT, N, Z_C, G = 0.025, 40, 0.53, 9.81
PLAN = gait.WalkPlan()
REF = gait.zmp_reference(PLAN, DT, PLAN.duration + N * DT)
# (sample k, CoM velocity): the initial double support (feet side by side), left, right and
# left stance, a double support with the feet a step apart, each pushed so that the
# unconstrained linear MPC's preview leaves the shrunk support (by 30-121 mm, asserted below)
STATES = [(20, (0.0, 0.5)), (60, (0.0, 0.0)), (80, (0.0, 0.35)), (100, (0.3, -0.2)),
          (126, (0.2, 0.3))]  # fmt: skip
HARD = cm.ConstrainedMPCConfig(iterations=3000)  # far past convergence: the float64 optimum


def instance(k, vel, dtype=np.float64):
    c0 = np.zeros((3, 2))
    c0[0], c0[1] = REF.zmp[k], vel
    a, d = support.segments(REF, np.arange(k + 1, k + N + 1))
    return tuple(np.asarray(x, dtype) for x in (c0, REF.zmp[k + 1 : k + N + 1], a, d))


def slsqp(cfg, c0, zr, a, d):
    """The QP of the module docstring with S_i as half-planes, solved by SLSQP (float64)."""
    m = condensed_maps(DT, N)
    Px, P = m.x_pos - Z_C / G * m.x_acc, m.u_pos - Z_C / G * m.u_acc
    F = Px @ c0
    h = np.asarray(cfg.half)
    corners = np.array([[sx, sy] for sx in (1, -1) for sy in (1, -1)]) * h
    rows, rhs = [], []
    for i in range(N):
        hull = ConvexHull(np.concatenate([a[i] + corners, a[i] + d[i] + corners]))
        for n_, off in zip(hull.equations[:, :2], hull.equations[:, 2], strict=True):
            rows.append((P[i][:, None] * n_[None, :]).reshape(-1))  # n . Z_i <= -off
            rhs.append(-off - n_ @ F[i])
    A, b = np.array(rows), np.array(rhs)
    q, r = cfg.zmp_weight, cfg.jerk_weight

    def cost(u):
        e = F + P @ u.reshape(N, 2) - zr
        return 0.5 * q * np.sum(e * e) + 0.5 * r * np.sum(u * u)

    def grad(u):
        return (q * P.T @ (F + P @ u.reshape(N, 2) - zr) + r * u.reshape(N, 2)).reshape(-1)

    res = minimize(cost, np.zeros(2 * N), jac=grad, method="SLSQP",
                   constraints=[{"type": "ineq", "fun": lambda u: b - A @ u, "jac": lambda u: -A}],
                   options={"maxiter": 2000, "ftol": 1e-16})  # fmt: skip
    assert res.success, res.message
    U = res.x.reshape(N, 2)
    return U, F + P @ U


def run(cfg, k, vel, dtype=jnp.float32, warm=None):
    c0, zr, a, d = (jnp.asarray(x, dtype) for x in instance(k, vel))
    op = cm.operator(DT, N, Z_C, G, cfg, dtype)
    return cm.solve(cfg, op, c0, zr, a, d, warm)


@pytest.fixture(scope="module")
def optima():
    return {k: slsqp(HARD, *instance(k, vel)) for k, vel in STATES}


@pytest.mark.parametrize("k, vel", STATES)
def test_admm_reaches_the_slsqp_optimum_of_the_half_plane_qp(optima, k, vel):
    """float64 (x64 on: the reference's precision), 3000 iterations: the ADMM's fixed point is
    the QP's optimum. Measured: ZMP within 9e-7 m, first jerk within 1.2e-5 m/s^3 of
    |U_0| >= 6.9 (SLSQP stops at ftol 1e-16)."""
    U_ref, Z_ref = optima[k]
    with jax.enable_x64(True):
        sol = run(HARD, k, vel, jnp.float64)
    np.testing.assert_allclose(np.asarray(sol.zmp), Z_ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(sol.U[0]), U_ref[0], rtol=1e-4, atol=1e-3)
    assert float(sol.violation) < 1e-9
    # the constraints bind: the unconstrained plan leaves the shrunk support by 30-121 mm
    c0, zr, a, d = instance(k, vel)
    free = np.asarray(linear_mpc.solve(DT, jnp.asarray(c0), jnp.asarray(zr), Z_C, 1e-6).zmp)
    assert support.closest_point(free, a, d, HARD.half)[1].max() > 0.025


@pytest.mark.parametrize("k, vel", STATES)
def test_default_settings_in_float32_are_at_the_optimum(optima, k, vel):
    """40 cold iterations in float32 (the closed loops' setting, without the warm start they
    have there). Measured: first jerk within 1.6e-6 relative, the plan 5e-6 m at most outside
    the support; bounds 100 times those."""
    U_ref, _ = optima[k]
    sol = run(cm.ConstrainedMPCConfig(), k, vel)
    err = np.abs(np.asarray(sol.U[0]) - U_ref[0]).max() / np.abs(U_ref[0]).max()
    assert err < 2e-4
    assert float(sol.violation) < 5e-4
    flags = np.asarray(cm.flags(sol))
    assert flags[0] and not flags[2] and not flags[4]


def test_where_no_constraint_binds_it_is_the_unconstrained_linear_mpc():
    """Standing in double support at the ZMP reference: the linear MPC's preview stays inside
    the shrunk support, and the constrained MPC plans the same jerks (float32: 1e-3 of the
    largest, the two solves' different roundings)."""
    c0, zr, a, d = instance(10, (0.0, 0.0))
    free = linear_mpc.solve(DT, jnp.asarray(c0, jnp.float32), jnp.asarray(zr, jnp.float32),
                            Z_C, 1e-6)  # fmt: skip
    assert support.closest_point(np.asarray(free.zmp, float), a, d, HARD.half)[1].max() < 1e-12
    sol = run(cm.ConstrainedMPCConfig(), 10, (0.0, 0.0))
    scale = np.abs(np.asarray(free.U)).max()
    np.testing.assert_allclose(np.asarray(sol.U), np.asarray(free.U), atol=1e-3 * scale)


def test_exact_penalty_softens_the_constraints_below_the_multipliers_they_need():
    """2 m/s sideways in single support. Without jerk bounds the cart-table preview can always
    hold the ZMP in the sole (the CoM diverges past the horizon instead), at a price: the hard
    solution's multipliers reach 1.6 (measured; 0.7 at 1 m/s, 7.1 at 8 m/s). The default
    penalty 10 is above them: the constraints hold. Penalties of 0.5 and 1 are below: the plan
    leaves the support, less so for the larger penalty, finite, flagged, its multipliers
    within the penalty, also from a warm start."""
    state = (80, (0.0, 2.0))
    hard = run(cm.ConstrainedMPCConfig(iterations=400), *state)
    assert float(hard.violation) < 1e-4 and not np.asarray(cm.flags(hard))[4]
    viol = []
    for kappa in (0.5, 1.0):
        cfg = cm.ConstrainedMPCConfig(iterations=400, penalty=kappa)
        sol = run(cfg, *state)
        assert np.isfinite(np.asarray(sol.U)).all() and np.asarray(cm.flags(sol))[4]
        assert np.linalg.norm(np.asarray(sol.state.y), axis=-1).max() <= kappa * (1 + 1e-5)
        again = run(cfg, *state, warm=cm.shift(sol.state, 1))
        assert np.linalg.norm(np.asarray(again.state.y), axis=-1).max() <= kappa * (1 + 1e-5)
        viol.append(float(sol.violation))
    assert viol[0] > viol[1] > cm.INFEASIBLE_TOL


def test_operator_in_float32_matches_float64():
    """M and G through B = P^-1 in float32 (the operator docstring): measured 5.8e-7 of the
    largest entry; also under jit with a traced CoM height and under vmap."""
    cfg = cm.ConstrainedMPCConfig()
    m = condensed_maps(DT, N)
    P = m.u_pos - Z_C / G * m.u_acc
    Gm = np.linalg.solve((cfg.zmp_weight + cfg.rho) * P.T @ P + cfg.jerk_weight * np.eye(N), P.T)
    M = P @ Gm
    traced = jax.jit(lambda z: cm.operator(DT, N, z, G, cfg))(Z_C)
    batch = jax.vmap(lambda z: cm.operator(DT, N, z, G, cfg).M)(jnp.asarray([0.5, Z_C]))
    for got, want in ((traced.M, M), (traced.G, Gm), (batch[1], M)):
        assert np.abs(np.asarray(got) - want).max() < 5e-6 * np.abs(want).max()


def test_vmap_is_the_loop_of_single_solves():
    cfg = cm.ConstrainedMPCConfig()
    op = cm.operator(DT, N, Z_C, G, cfg)
    inst = [tuple(jnp.asarray(x, jnp.float32) for x in instance(k, v)) for k, v in STATES]
    stacked = [jnp.stack(x) for x in zip(*inst, strict=True)]
    batch = jax.jit(jax.vmap(lambda c, z, a, d: cm.solve(cfg, op, c, z, a, d).U))(*stacked)
    for i, args in enumerate(inst):
        one = cm.solve(cfg, op, *args).U
        np.testing.assert_allclose(np.asarray(batch[i]), np.asarray(one), rtol=1e-4, atol=1e-3)


def test_closest_point_in_jax_is_numpys_and_the_projection():
    """The jnp closest point equals numpy's (float32 rounding: 1e-6 m; before the
    coordinate-descent steps a near-tie in float32 put it 7.7e-5 m off with d along one axis),
    lies in the set, and no point of the set (sampled densely) is nearer."""
    rng = np.random.default_rng(0)
    a = rng.uniform(-0.1, 0.1, (64, 2))
    d = np.where(rng.uniform(size=(64, 1)) < 0.5, 0.0, rng.uniform(-0.15, 0.15, (64, 2)))
    d[8:24, 0] = 0.0  # the feet side by side (d along y), and one behind the other
    d[24:40:2, 1] = 0.0
    p = a + rng.uniform(-0.3, 0.3, (64, 2))
    q_np, dist_np = support.closest_point(p, a, d)
    q_j, dist_j = support.closest_point(*(jnp.asarray(x, jnp.float32) for x in (p, a, d)),
                                        xp=jnp)  # fmt: skip
    np.testing.assert_allclose(np.asarray(q_j), q_np, atol=1e-6)
    np.testing.assert_allclose(np.asarray(dist_j), dist_np, atol=1e-6)
    assert support.closest_point(q_np, a, d)[1].max() < 1e-12
    h = np.asarray(support.SOLE_HALF)
    lam = np.linspace(0, 1, 41)[:, None, None]
    e = np.stack(np.meshgrid(np.linspace(-1, 1, 41), np.linspace(-1, 1, 41)), -1).reshape(-1, 2)
    for i in range(0, 40, 3):
        pts = (a[i] + lam * d[i] + e[None] * h).reshape(-1, 2)
        assert np.linalg.norm(pts - p[i], axis=-1).min() >= dist_np[i] - 1e-12


def test_bad_settings_and_shapes_name_the_field():
    for kw, field in (({"margin": 0.04}, "margin"), ({"iterations": 0}, "iterations"),
                      ({"relaxation": 2.0}, "relaxation"), ({"penalty": 0.0}, "penalty"),
                      ({"jerk_weight": 0.0}, "jerk_weight"), ({"zmp_weight": -1.0}, "zmp_weight"),
                      ({"rho": float("nan")}, "rho")):  # fmt: skip
        with pytest.raises(ConfigError, match=f"constrained_mpc.{field} ="):
            cm.ConstrainedMPCConfig(**kw)
    with pytest.raises(ConfigError, match="constrained_mpc.margin"):
        config_from_dict({"constrained_mpc": {"margin": 0.05}})
    cfg = cm.ConstrainedMPCConfig()
    op = cm.operator(DT, N, Z_C, G, cfg)
    c0, zr, a, d = (jnp.asarray(x, jnp.float32) for x in instance(60, (0.0, 0.0)))
    with pytest.raises(StateError, match="constrained_mpc.support_a"):
        cm.solve(cfg, op, c0, zr, a[:-1], d)
    with pytest.raises(StateError, match="constrained_mpc.c0"):
        cm.solve(cfg, op, c0[:2], zr, a, d)
    # the operator's own inputs (dt 0 and a NaN height gave a non-finite M without a word)
    for args, field in (((0.0, N, Z_C, G), "dt"), ((-DT, N, Z_C, G), "dt"),
                        ((DT, 0, Z_C, G), "n"), ((DT, N, float("nan"), G), "z_c"),
                        ((DT, N, -Z_C, G), "z_c"), ((DT, N, Z_C, 0.0), "g"),
                        ((DT, N, "0.8", G), "z_c"), ((DT, N, True, G), "z_c"),
                        ((DT, N, Z_C, 9.81 + 1j), "g")):  # fmt: skip
        with pytest.raises(ConfigError) as info:
            cm.operator(*args, cfg)
        assert info.value.field == f"constrained_mpc.{field}"
    jax.jit(lambda z: cm.operator(DT, N, z, G, cfg).M)(jnp.float32(Z_C))  # traced: not read


def test_reduced_model_walk_keeps_the_plan_in_the_support():
    """The default walk on the reduced model, its pushes at three times the default (120 N
    for 0.1 s: at the default the linear MPC's plan stays inside the shrunk support and the
    constraints never bind). Replanned from the states the linear MPC's own walk measured,
    its preview leaves the support (measured 35 mm, at 2 steps); the constrained MPC's walk
    has every solve converged and every plan inside (flag 4: within INFEASIBLE_TOL), and the
    constraints changed the motion (the commanded accelerations differ)."""
    cfg = DMPCConfig()
    w = default_weights(jnp.float32)
    T = 200  # 5 s: both pushes of the default scenario (2.0 s, 3.0 s)
    t = np.arange(T) * DT
    pushes = config_from_dict({}).scenario.pushes
    forces = jnp.asarray(reduced_sim.push_forces(t, pushes, 3.0), jnp.float32)
    seg = tuple(jnp.asarray(x, jnp.float32) for x in support.segments(REF))
    c0 = jnp.asarray(np.stack([REF.zmp[0], [0, 0], [0, 0]]), jnp.float32)
    zr = jnp.asarray(REF.zmp, jnp.float32)

    lin = jax.tree.map(np.asarray, jax.jit(lambda: reduced_sim.rollout(
        "linear_mpc", cfg, w, zr, forces, c0, Z_C))())  # fmt: skip
    con = jax.tree.map(np.asarray, jax.jit(lambda: reduced_sim.rollout(
        "constrained_mpc", cfg, w, zr, forces, c0, Z_C, support=seg,
        cmpc=cm.ConstrainedMPCConfig()))())  # fmt: skip
    windows = np.arange(T)[:, None] + np.arange(1, N + 1)[None]  # rows k+1..k+N
    plans = jax.vmap(lambda c, z: linear_mpc.solve(DT, c, z, Z_C, 1e-6).zmp)(
        jnp.asarray(lin.c), jnp.asarray(REF.zmp[windows], jnp.float32)
    )
    a, d = support.segments(REF, windows.reshape(-1))
    out = support.closest_point(np.asarray(plans, float).reshape(-1, 2), a, d, HARD.half)[1]
    assert out.max() > 0.02
    flags = con.flags
    assert flags[:, 0].all() and not flags[:, 2].any() and not flags[:, 4].any()
    assert (con.iterations == 40).all() and np.isfinite(con.cop).all()
    assert np.abs(con.c[:, 2] - lin.c[:, 2]).max() > 0.1  # m/s^2
