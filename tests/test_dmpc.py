"""The dual decomposition (12)-(14) against the centralized solve, constraint (2), JAX hygiene.

The centralized references (damped Newton in float64, and IPOPT in test_casadi_reference.py)
solve exactly the same problem (11a). The DMPC runs in float32, its production dtype.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from known_problems import PUSHES, walking_problem

import jaxdmpc as jd
from jaxdmpc import centralized, preconditioning
from jaxdmpc import dual_decomposition as dd
from jaxdmpc.benchmarks.states import bound_active_problems
from jaxdmpc.errors import ConfigError, StateError
from jaxdmpc.linalg import JITTER

# float32 DMPC against the float64 optimum: the objective is flat (omega_u-sized curvature)
# along the divergent mode, so 1e-4 relative is what float32 iterates resolve.
OBJECTIVE_RTOL = 1e-4
CONSENSUS_TOL = 1e-3  # the target for ||Phi - U|| / ||U|| and ||Theta - V|| / ||V||
# ||U - U*|| / ||U*|| and ||V - V*|| / ||V*|| against the float64 optimum: the float32 DMPC
# is within 3.8e-6 (U) and 1.6e-5 (V) on the nominal state, 2.3e-4 and 3.7e-4 on lateral_0.6
# (the worst pushed state); the un-iterated first guess is 3.2e-3 off in U on the nominal
# state, 0.19-0.39 on the pushed ones, and 1.0 in V everywhere (its height LQ gives V = 0).
TRAJECTORY_RTOL = 1e-3
# (2) on the returned z'' = z''_0 + dt cumsum(V), float32: rounding of the cumsum.
ACCEL_ATOL = 1e-4 * 9.81


def _rel(x, ref):
    return float(np.linalg.norm(np.asarray(x, np.float64) - ref) / np.linalg.norm(ref))


def _consensus(cfg, sol):
    """||Phi - U|| / ||U|| and ||Theta - V|| / ||V|| on the n coupled steps, from the
    returned state itself (not the solver's log, which its own stopping test reads)."""
    s, n = sol.state, cfg.n_couple
    ru = np.linalg.norm(np.asarray(s.Phi[:n] - s.U[:n])) / np.linalg.norm(np.asarray(s.U[:n]))
    rv = np.linalg.norm(np.asarray(s.Theta[:n] - s.V[:n])) / np.linalg.norm(np.asarray(s.V[:n]))
    return float(ru), float(rv)


@pytest.fixture(scope="module")
def central_refs():
    """The float64 centralized optimum of (11a) per state: converged, or no reference."""
    cfg = jd.DMPCConfig()
    refs = {}
    with jax.enable_x64(True):
        for name, push in PUSHES.items():
            ref = centralized.solve_jit(cfg, walking_problem(cfg, push, jnp.float64), "11a", 200)
            assert bool(ref.converged), (name, float(ref.grad_norm))
            refs[name] = (float(ref.cost), np.asarray(ref.U), np.asarray(ref.V))
    return refs


_first_guess = jax.jit(lambda cfg, p: dd.assemble(cfg, p, dd.init_state(cfg, p)), static_argnums=0)


# Both schemes on every state: the paper's dual scheme with its default damped dual step
# (dual_step 0.5; the full step stops unconverged on lateral_0.6, experiments/dual_step.py).
CASES = [(n, s) for s in ("admm", "dual") for n in PUSHES]


@pytest.mark.parametrize("name, scheme", CASES)
def test_distributed_matches_centralized(name, scheme, central_refs):
    cfg = jd.DMPCConfig(scheme=scheme)
    p = walking_problem(cfg, PUSHES[name])
    sol = jd.solve_jit(cfg, p)
    ref, U_ref, V_ref = central_refs[name]
    assert bool(sol.flags.converged)
    assert abs(float(sol.cost) - ref) <= OBJECTIVE_RTOL * abs(ref), (float(sol.cost), ref)
    assert _rel(sol.U, U_ref) <= TRAJECTORY_RTOL and _rel(sol.V, V_ref) <= TRAJECTORY_RTOL
    # the test discriminates: the first guess alone would fail it (its cost alone would pass
    # the objective check on the nominal state: 9.8e-4 relative, under 10 OBJECTIVE_RTOL)
    U0, V0 = _first_guess(jd.DMPCConfig(), p)  # the scheme plays no part: one compile
    assert max(_rel(U0, U_ref), _rel(V0, V_ref)) > TRAJECTORY_RTOL
    ru, rv = _consensus(cfg, sol)
    assert ru < CONSENSUS_TOL and rv < CONSENSUS_TOL, (ru, rv)
    assert not bool(sol.flags.nonfinite) and not bool(sol.flags.outside_cone)


def test_paper_convergence_claim_nominal():
    """Paper, section IV.C: fewer than 30 descent iterations on the nominal walking state."""
    cfg = jd.DMPCConfig()  # paper's horizons: n_b = 1.0 s, n_s = n_t = 0.25 s at dt = 25 ms
    assert (cfg.n_b * cfg.dt, cfg.n_s * cfg.dt, cfg.n_t * cfg.dt) == (1.0, 0.25, 0.25)
    for scheme in ("admm", "dual"):
        sol = jd.solve_jit(
            dataclasses.replace(cfg, scheme=scheme), walking_problem(cfg, PUSHES["nominal"])
        )
        assert bool(sol.flags.converged) and int(sol.iterations) < 30, (scheme, sol.iterations)


# From the fifth iteration on the nominal state, J^b (0.2201) changes by a few ulps per
# step, so Armijo's test decides on rounding and the two searches' last-bit different iterates
# take different steps from there (measured: 8 and 11 iterations on the Intel hosts of earlier
# runs, the same optimum). The sequential search compares two rounded values of J there and
# can exhaust its halvings (BENCHMARKS.md): on an AMD EPYC host with AVX-512 (2026-12-24) it
# took 19 iterations, with 13 trials in three of them, where the parallel and ray searches
# took 8. So the bound is one-sided: the fast searches need at most ITERATION_SLACK more
# iterations than the sequential one, however many that one's rounding costs it.
ITERATION_SLACK = 4


@pytest.mark.parametrize("search", ["parallel", "ray"])
@pytest.mark.parametrize("name", ["nominal", "lateral_0.6"])
def test_line_searches_take_the_sequential_step(name, search):
    """All trial steps at once (``parallel``: each evaluated; ``ray``: in closed form), the
    first sufficient one taken: the sequential search's step.

    Same iterates up to float32 rounding of alpha0 beta^k against k halvings (exact for
    beta = 0.5, but the iterates then differ in the last bits through the cone cap) and of
    the trial costs, so the solutions agree within the objective tolerance and the halving
    counts on the first iterations exactly; the fast search takes at most ITERATION_SLACK
    iterations more than the sequential one."""
    cfg = jd.DMPCConfig(line_search="sequential")
    p = walking_problem(cfg, PUSHES[name])
    seq = jd.solve_jit(cfg, p)
    par = jd.solve_jit(dataclasses.replace(cfg, line_search=search), p)
    assert bool(par.flags.converged)
    # The parallel search makes the sequential one's Armijo test on the same rounded values:
    # where that one exhausts its halvings at J's rounding floor, so may it (the nominal
    # state's last three iterations on the AMD EPYC host since 2026-12-24's seventh session:
    # 13 trials each for both, where the rounding before gave 2, 2 and 5). The ray's closed
    # form reads a change below J's rounding as none and never fails there.
    if search == "ray" or not bool(seq.flags.line_search_failed):
        assert not bool(par.flags.line_search_failed)
    assert abs(float(par.cost) - float(seq.cost)) <= OBJECTIVE_RTOL * abs(float(seq.cost))
    np.testing.assert_array_equal(np.asarray(par.log.ls_b[:3]), np.asarray(seq.log.ls_b[:3]))
    np.testing.assert_array_equal(np.asarray(par.log.ls_s[:3]), np.asarray(seq.log.ls_s[:3]))
    assert int(par.iterations) <= int(seq.iterations) + ITERATION_SLACK, (
        int(par.iterations),
        int(seq.iterations),
    )


@pytest.mark.parametrize("scheme", ["admm", "dual"])
@pytest.mark.parametrize("name", ["falling", "dropping"])
def test_ray_line_search_where_constraint_2_binds(name, scheme):
    """Where (2) binds on the search ray the ray search runs the exact trials one after another
    (the projector acts there, and the trials are not the ray's): the first iterations take
    the sequential search's steps, and the solve ends where the sequential one does. The
    states are unconverged at max_iter except the dual scheme's ``falling`` (the iterates then
    drift apart by rounding: BOUND_COST_RTOL, UNCONVERGED_COST_RTOL). Two converged solves are
    compared by their cost (11a); otherwise by the last subproblem costs J^b + J^s: (11a) at
    an unconverged iterate is evaluated on the assembled plan, which moves with the consensus
    residual (2e-3 there) by more than the iterates' costs do, and may even leave the friction
    cone (infinite cost: the dual scheme's ``dropping`` on the Intel hosts of earlier runs, on
    both searches; the ADMM's sequential ``dropping`` on the AMD EPYC host, 2026-12-25)."""
    cfg = jd.DMPCConfig(scheme=scheme, line_search="sequential")
    p = bound_active_problems(cfg)[name]
    seq = jd.solve_jit(cfg, p)
    ray = jd.solve_jit(dataclasses.replace(cfg, line_search="ray"), p)
    np.testing.assert_array_equal(np.asarray(ray.log.ls_b[:3]), np.asarray(seq.log.ls_b[:3]))
    np.testing.assert_array_equal(np.asarray(ray.log.ls_s[:3]), np.asarray(seq.log.ls_s[:3]))
    converged = bool(seq.flags.converged) and bool(ray.flags.converged)
    if converged:
        c_seq, c_ray = float(seq.cost), float(ray.cost)
    else:  # finite: a line search accepts only trials of finite J
        c_seq, c_ray = (float(s.log.J_b[-1] + s.log.J_s[-1]) for s in (seq, ray))
    assert np.isfinite(c_seq) and np.isfinite(c_ray), (c_seq, c_ray)
    rtol = BOUND_COST_RTOL if converged else UNCONVERGED_COST_RTOL
    assert abs(c_ray - c_seq) <= rtol * abs(c_seq), (c_ray, c_seq)
    if not converged:  # ... and no farther from consensus: a lower J is progress, not a collapse
        res = [max(float(s.log.res_u[-1]), float(s.log.res_v[-1])) for s in (seq, ray)]
        assert res[1] <= RESIDUAL_FACTOR * res[0], res
    lb = -p.weights.gravity + cfg.accel_margin
    acc = float(p.z0[2]) + cfg.dt * np.cumsum(np.asarray(ray.V))
    assert acc.min() >= lb - ACCEL_ATOL


# The bound-active states' costs, ray against sequential search (unconverged at max_iter, so
# the last iterate depends on rounding). Measured on the Intel hosts of earlier runs, by (11a):
# 1.2e-4 on "dropping" (admm), 2.4e-5 on "falling"; twice the largest. On an AMD EPYC host
# (AVX-512, 2026-12-24) (11a) of the unconverged "dropping" differed by 5.6e-4 (dual) and
# 2.1e-4 (admm) while its J^b + J^s agreed within 1.4e-6 (what the test compares there), and
# the converged dual "falling" by 1.9e-7.
BOUND_COST_RTOL = 2.5e-4
# Unconverged since the Schur complement by the Woodbury identity (e516af0), the ADMM's
# "dropping" separates further: the sequential search's iterates swing (J^b + J^s from 1308 to
# 2242 over iterations 12-27, then 1821-1836) and end at 1823.95 with consensus residual
# 0.122, where the ray's descend steadily to 1818.85 at 0.024: 2.8e-3 apart, the ray further
# along (AMD EPYC host, 2026-12-25; the other unconverged cases within 2e-6 there). So the
# unconverged comparison allows 5e-3 (a margin of 1.8) and asks the ray's last residual
# max(res_u, res_v) to be at most twice the sequential search's (measured 0.20x on
# "dropping", 0.98x on the ADMM's "falling", 1x on the dual's "dropping").
UNCONVERGED_COST_RTOL = 5e-3
RESIDUAL_FACTOR = 2.0


def test_full_problem_9_is_close_to_sequential_split():
    """(11) is 'not strictly equivalent' to (9); the gap is small when H^t is a refinement.

    Measured on lateral_0.3: under 5 % with Omega_z = (3, 1, 0.05), 11.8 % with the stiffer
    (30, 10, 0.5) of the closed loop (the height can no longer absorb what the torso stage
    would); the bound says "the same order", 15 %.
    """
    cfg = jd.DMPCConfig()
    with jax.enable_x64(True):
        p = walking_problem(cfg, PUSHES["lateral_0.3"], jnp.float64)
        full = centralized.solve_jit(cfg, p, "9", 200)
        split = jd.solve_jit(cfg, p)
        seq = float(split.cost + split.cost_t)
        assert float(full.cost) <= seq * (1 + 1e-9)
        assert seq - float(full.cost) <= 0.15 * float(full.cost)


def test_torso_stage_is_the_exact_minimiser():
    cfg = jd.DMPCConfig()
    with jax.enable_x64(True):
        p = walking_problem(cfg, PUSHES["diagonal"], jnp.float64)
        sol = jd.solve_jit(cfg, p)
        grad = jax.grad(
            lambda W: jd.objectives.G_tipover(cfg, p, sol.U[: cfg.n_t], sol.V[: cfg.n_t], W)
        )
        g, g0 = jnp.max(jnp.abs(grad(sol.W))), jnp.max(jnp.abs(grad(jnp.zeros_like(sol.W))))
        # spd_solve's Tikhonov term (linalg.JITTER = 1e-7 of the mean diagonal) leaves
        # grad = jitter * W* at the solve: measured 6.4e-8 of the gradient at W = 0
        # (float64 rounding alone: cond 1.1e3 * eps ~ 2e-13).
        assert float(g) < 1e-6 * float(g0), (float(g), float(g0))
        assert float(jnp.max(jnp.abs(sol.W))) > 0  # the torso does move under a push


@settings(max_examples=25, deadline=None)
@given(
    vy=st.floats(-1.0, 1.0),
    vx=st.floats(-1.0, 1.0),
    zdd=st.floats(-9.0, 5.0),
    zd=st.floats(-0.5, 0.5),
    ay=st.floats(-3.0, 3.0),
    z=st.floats(0.3, 0.8),
)
def test_constraint_2_holds_on_every_returned_trajectory(vy, vx, zdd, zd, ay, z):
    cfg = jd.DMPCConfig(max_iter=20)
    c0 = [[0.0, 0.0], [0.1 + vx, vy], [0.0, ay]]
    p = jd.make_problem(cfg, c0, [z, zd, zdd], np.zeros((cfg.n_preview, 2)), z_ref=[0.53, 0.0, 0.0])
    sol = _solve_small(cfg, p)
    lb = -p.weights.gravity + cfg.accel_margin
    acc = jd.preview.preview(p.z0, sol.V, cfg.dt).acc  # the dynamics, not the projector's helper
    assert float(jnp.min(acc)) >= float(lb) - ACCEL_ATOL
    assert np.isfinite(np.asarray(sol.U)).all() and np.isfinite(np.asarray(sol.V)).all()


_solve_small = jax.jit(dd.solve, static_argnums=0)


def test_projector_properties():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        V = jnp.asarray(rng.normal(size=30) * 200)
        lb = -9.81 + 0.5
        P = jd.constraints.project_vertical(0.3, V, 0.025, lb)
        acc = jd.constraints.vertical_accelerations(0.3, P, 0.025)
        assert float(acc.min()) >= lb - 1e-12
        np.testing.assert_allclose(jd.constraints.project_vertical(0.3, P, 0.025, lb), P)
        feas = jnp.zeros(30)
        np.testing.assert_allclose(jd.constraints.project_vertical(0.3, feas, 0.025, lb), feas)


def test_state_keeps_dtype_and_shape_through_jit_scan_vmap():
    cfg = jd.DMPCConfig()
    probs = [walking_problem(cfg, push) for push in PUSHES.values()]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *probs)
    sols = jax.jit(jax.vmap(lambda p: dd.solve(cfg, p)))(batch)
    single = dd.solve_jit(cfg, probs[1])
    for a, b in zip(jax.tree.leaves(sols), jax.tree.leaves(single), strict=True):
        assert a.shape == (len(probs),) + b.shape and a.dtype == b.dtype
    # batched and single float32 solves differ in summation order; both converge to the same
    # optimum within the solver's tolerance.
    np.testing.assert_allclose(sols.cost[1], single.cost, rtol=1e-4)
    # warm start keeps the state's structure; the scan over control steps sees a fixed type.
    s0 = single.state
    s1 = dd.warm_start(cfg, probs[1], s0, 1)
    assert jax.tree.structure(s0) == jax.tree.structure(s1)
    for a, b in zip(jax.tree.leaves(s0), jax.tree.leaves(s1), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
    assert sols.log.J_b.shape == (len(probs), cfg.max_iter)
    assert sols.U.dtype == jnp.float32


def test_vmap_over_weights_and_mu_without_recompiling():
    cfg = jd.DMPCConfig(max_iter=10)
    base = walking_problem(cfg, PUSHES["lateral_0.3"])
    mus = jnp.array([0.3, 0.5, 0.8], jnp.float32)
    batch = jax.vmap(lambda m: base._replace(weights=base.weights._replace(mu=m)))(mus)
    f = jax.jit(jax.vmap(lambda p: dd.solve(cfg, p)))
    sols = f(batch)
    costs = np.asarray(sols.cost)
    assert costs[0] > costs[1] > costs[2]  # less friction: a costlier slippage term
    # other values of mu and of a weight: the same compiled function (jit's cache, one entry)
    other = batch._replace(
        weights=batch.weights._replace(mu=mus + 0.1, omega_b=batch.weights.omega_b * 2)
    )
    other_costs = np.asarray(f(other).cost)
    assert f._cache_size() == 1
    assert not np.array_equal(other_costs, costs)  # the new values were used


def test_inactive_instance_does_not_hold_the_batch():
    """``active=False`` (the closed loop's fallen robot): no iteration, the initial state's
    plan; under vmap the other instances' results are those of their own solves, and the
    batch stops when they have converged (the inactive one would need more)."""
    cfg = jd.DMPCConfig()
    probs = [walking_problem(cfg, PUSHES[n]) for n in ("nominal", "lateral_0.3", "lateral_0.6")]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *probs)
    f = jax.jit(jax.vmap(lambda p, a: dd.solve(cfg, p, None, a)))
    every = f(batch, jnp.asarray([True, True, True]))
    some = f(batch, jnp.asarray([True, True, False]))
    slow = int(np.argmax(every.iterations))
    assert slow == 2 and int(every.iterations[2]) > int(every.iterations[:2].max())
    # the active instances: bitwise their results in the all-active batch (frozen once
    # converged, so the batch's length does not touch them)
    for field in ("U", "V", "W", "cost", "iterations"):
        np.testing.assert_array_equal(getattr(some, field)[:2], getattr(every, field)[:2])
    np.testing.assert_array_equal(some.flags.converged[:2], every.flags.converged[:2])
    # the inactive one: no iteration, the first guess's plan, not converged
    assert int(some.iterations[2]) == 0 and not bool(some.flags.converged[2])
    # (the first guess of the same vmapped program: a program of its own rounds the float32
    # least squares, condition ~1e5, differently, by up to 8e-4 relative here)
    guess = jax.jit(jax.vmap(lambda p: dd.assemble(cfg, p, dd.init_state(cfg, p))))(batch)
    np.testing.assert_allclose(some.U[2], guess[0][2], rtol=0, atol=1e-5 * np.abs(guess[0]).max())
    np.testing.assert_array_equal(some.log.J_b[2], np.zeros(cfg.max_iter))
    # None is active
    one = dd.solve_jit(cfg, probs[0])
    assert int(one.iterations) == int(every.iterations[0])


def test_nan_state_is_flagged_not_propagated():
    cfg = jd.DMPCConfig(max_iter=5)
    p = walking_problem(cfg)
    p = p._replace(c0=p.c0.at[1, 0].set(jnp.nan))
    sol = dd.solve_jit(cfg, p)
    assert bool(sol.flags.nonfinite)
    for x in (sol.U, sol.V):  # the fallback: zeros (the first guess is NaN too)
        np.testing.assert_array_equal(np.asarray(x), 0.0)
    assert np.isfinite(np.asarray(sol.W)).all()
    with pytest.raises(StateError, match="problem.c0"):
        jd.validate_problem(cfg, p)


def test_nan_weights_and_broken_multipliers_are_flagged():
    """A NaN friction estimate is a non-finite input, not "outside the cone"; a zero slippage
    weight under the dual scheme makes M_P singular and the multipliers NaN while U, V stay
    finite: flagged too, and the first guess returned."""
    cfg = jd.DMPCConfig(max_iter=5)
    p = walking_problem(cfg)
    sol = dd.solve_jit(cfg, p._replace(weights=p.weights._replace(mu=jnp.float32(jnp.nan))))
    assert bool(sol.flags.nonfinite)
    p0 = walking_problem(cfg, (0.0, 0.3), omega_s=0.0)
    cfg_d = jd.DMPCConfig(max_iter=5, scheme="dual")
    sol = dd.solve_jit(cfg_d, p0)
    assert bool(sol.flags.nonfinite)
    # the first guess, from a program of its own: it rounds the float32 least squares
    # (condition ~1e5) differently, by up to 8e-4 relative (test above)
    U0, V0 = (np.asarray(x) for x in _first_guess(cfg_d, p0))
    for got, want in ((sol.U, U0), (sol.V, V0)):
        np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=1e-3 * np.abs(want).max())


def test_measured_state_outside_cone_is_reported():
    cfg = jd.DMPCConfig(max_iter=10)
    p = jd.make_problem(cfg, [[0, 0], [0, 0], [6.0, 0.0]], [0.53, 0, 0], np.zeros((40, 2)))
    sol = dd.solve_jit(cfg, p)
    assert bool(sol.flags.measured_outside_cone)
    # the preview from step 1 is pulled back inside the cone: the barrier stays finite
    assert not bool(sol.flags.outside_cone) and np.isfinite(float(sol.cost))


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(n_s=50), "dmpc.n_s"),
        (dict(n_t=41), "dmpc.n_t"),
        (dict(dt=0.0), "dmpc.dt"),
        (dict(dt=-0.01), "dmpc.dt"),
        (dict(n_b=20, n_s=10), "dmpc.n_preview"),
        (dict(scheme="newton"), "dmpc.scheme"),
        (dict(max_iter=0), "dmpc.max_iter"),
        (dict(line_search="wolfe"), "dmpc.line_search"),
        (dict(dual_step=-1.0), "dmpc.dual_step"),
        (dict(dual_step=float("nan")), "dmpc.dual_step"),
        (dict(tol_consensus=float("inf")), "dmpc.tol_consensus"),
        (dict(tol_stationarity=float("inf")), "dmpc.tol_stationarity"),
    ],
)
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        jd.DMPCConfig(**kwargs)


@pytest.mark.parametrize(
    "field, value", [("mu", 0.0), ("mu", -0.5), ("mass", 0.0), ("omega_b", -1.0)]
)
def test_bad_weights_name_the_field(field, value):
    """A bad weight is refused where it is made (default_weights) and, set on a problem's
    weights directly, by the eager check (validate_problem)."""
    cfg = jd.DMPCConfig()
    with pytest.raises(ConfigError, match=f"weights.{field}"):
        jd.default_weights(**{field: value})
    p = walking_problem(cfg)
    p = p._replace(weights=p.weights._replace(**{field: jnp.float32(value)}))
    with pytest.raises(ConfigError, match=f"weights.{field}"):
        jd.validate_problem(cfg, p)
    with pytest.raises(ConfigError, match="weights.nope"):
        jd.default_weights(nope=1.0)


def _flat_direction(direction, m, shape, a, b):
    return direction(m, jnp.asarray(a).reshape(shape), jnp.asarray(b))


def _inverse_metric_in_accelerations(direction, n_h, n_v, dt):
    """K = M^-1 in (h, y) coordinates, y = z''_0 + dt T v: the columns of -direction(e_i),
    carried to accelerations by J = blockdiag(I, dt T)."""
    eye = np.eye(n_h + n_v)
    cols = [np.concatenate([np.ravel(a) for a in direction(e[:n_h], e[n_h:])]) for e in eye]
    K = -np.stack(cols, axis=1)
    J = np.eye(n_h + n_v)
    J[n_h:, n_h:] = dt * np.tril(np.ones((n_v, n_v)))
    return J @ K @ J.T, J


@pytest.mark.parametrize("name", ["falling", "dropping"])
def test_two_metric_direction_is_the_reduced_newton_step(name):
    """Where (2) binds, the balance and slippage directions are Bertsekas' two-metric step:
    in acceleration coordinates, d_F = -(M_FF)^-1 g_F on the free variables (the horizontal
    jerks among them) and d_I = -diag(K)_I g_I, stopped at the bound, on the bound-active
    ones, against a dense float64 construction of the same step: the metric's inverse from
    its action on unit vectors, carried to accelerations, M_FF solved by numpy. Tolerance
    1e-8 of the largest entry: two float64 routes to one solution (the dense one inverts K,
    whose acceleration block has condition up to 4.5e5 here: cond * eps ~ 1e-10).
    The active-set rule itself is the implementation's (EPS_ACTIVE, the gradient's sign)."""
    cfg = jd.DMPCConfig()
    with jax.enable_x64(True):
        p = bound_active_problems(cfg, jnp.float64)[name]
        s = dd.init_state(cfg, p)
        m = dd._metrics_at(cfg, p, s, preconditioning.height_tracking_hessian(cfg, p))
        lb = float(-p.weights.gravity + cfg.accel_margin)
        za0 = float(p.z0[2])
        blocks = {
            "balance": (s.U, s.Theta, functools.partial(
                preconditioning.balance_direction, dt=cfg.dt, omega_b=p.weights.omega_b),
                        functools.partial(preconditioning.balance_two_metric,
                                          omega_b=p.weights.omega_b)),
            "slippage": (s.Phi, s.V, preconditioning.slippage_direction,
                         preconditioning.slippage_two_metric),
        }  # fmt: skip
        n_active = 0
        for h, v, direction, two_metric in blocks.values():
            rng = np.random.default_rng(0)
            gh = jnp.asarray(rng.normal(size=h.shape))
            gv = jnp.asarray(rng.normal(size=v.shape))
            dh0, dv0 = direction(m, gh, gv)
            dh, dv = two_metric(m, dh0, dv0, za0, v, gv, cfg.dt, lb)
            nh = h.size
            flat = functools.partial(_flat_direction, direction, m, h.shape)
            Ky, J = _inverse_metric_in_accelerations(flat, nh, v.size, cfg.dt)
            g = np.linalg.solve(J.T, np.concatenate([np.ravel(gh), np.asarray(gv)]))
            y = za0 + cfg.dt * np.cumsum(np.asarray(v))
            active = np.zeros(nh + v.size, bool)
            active[nh:] = (y <= lb + preconditioning.EPS_ACTIVE) & (g[nh:] > 0)
            n_active += int(active.sum())
            F = ~active
            d = np.zeros_like(g)
            d[F] = -np.linalg.solve(np.linalg.inv(Ky)[np.ix_(F, F)], g[F])
            d[active] = np.maximum(-np.diag(Ky)[active] * g[active], lb - y[active[nh:]])
            ref = np.linalg.solve(J, d)
            got = np.concatenate([np.ravel(dh), np.asarray(dv)])
            np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())
        assert n_active > 0  # the bound is active at the first guess of these states


# float64 against float64: the matrix-free B^T a and the block elimination reach the dense
# results by other summation orders; the balance metric's condition (up to ~1e6 in U) times
# eps ~ 2e-10 bounds the direction's difference, B^T a's is a few eps of its largest entry.
COUPLING_RTOL = 1e-12
DIRECTION_RTOL = 1e-8
# the traces from the diagonals and the constant maps' row products against the formed
# matrices': sums of a few hundred positive float64 terms in other orders
TRACE_RTOL = 1e-12


@pytest.mark.parametrize("push", ["nominal", "lateral_0.6"])
def test_balance_direction_solves_the_dense_balance_metric(push):
    """The iteration's balance direction -M_b^-1 (gU, gT), B applied matrix-free from the
    Jacobians' diagonals (preconditioning.coupling_transpose), against numpy's solve of the
    dense metric [[A, 0, B_x], [0, A, B_y], [B_x^T, B_y^T, C]] of balance_blocks (ADMM's rho
    on the coupled entries, the inverses' Tikhonov terms), at the first guess and at a later
    iterate."""
    cfg = jd.DMPCConfig()
    with jax.enable_x64(True):
        p = walking_problem(cfg, PUSHES[push], jnp.float64)
        Hz = preconditioning.height_tracking_hessian(cfg, p)
        s0 = dd.init_state(cfg, p)
        s3 = dd.solve_jit(dataclasses.replace(cfg, max_iter=3), p).state
        nb, n = cfg.n_b, cfg.n_couple
        rng = np.random.default_rng(1)
        for s in (s0, s3):
            m = dd._metrics_at(cfg, p, s, Hz)
            c_b, z_b = dd.preview_many(((p.c0, s.U), (p.z0, s.Theta)), cfg.dt, cfg.preview_method)
            A, B, C = preconditioning.balance_blocks(cfg, p, c_b, z_b, Hz)
            A, B, C = np.asarray(A), [np.asarray(b) for b in B], np.asarray(C)
            rho = np.diag(float(s.rho) * (np.arange(nb) < n))
            A, C = A + rho, C + rho
            # the library's inverses regularise A and S by linalg.JITTER of a mean diagonal,
            # A's and C's (which bounds S's), both formed from the Jacobians' diagonals: the
            # same metric here, S's term carried to C
            *_, c_mean = preconditioning.balance_schur(cfg, p, c_b, z_b, s.rho, Hz)
            np.testing.assert_allclose(float(c_mean) * nb, np.trace(C), rtol=TRACE_RTOL)
            A = A + JITTER * np.trace(A) / nb * np.eye(nb)
            C = C + JITTER * np.trace(C) / nb * np.eye(nb)
            a = rng.normal(size=(nb, 2))
            got = np.asarray(preconditioning.coupling_transpose(
                m, jnp.asarray(a), cfg.dt, p.weights.omega_b))  # fmt: skip
            ref = B[0].T @ a[:, 0] + B[1].T @ a[:, 1]
            np.testing.assert_allclose(got, ref, rtol=0, atol=COUPLING_RTOL * np.abs(ref).max())
            Z = np.zeros((nb, nb))
            M = np.block([[A, Z, B[0]], [Z, A, B[1]], [B[0].T, B[1].T, C]])
            gU, gT = rng.normal(size=(nb, 2)), rng.normal(size=nb)
            dU, dT = preconditioning.balance_direction(
                m, jnp.asarray(gU), jnp.asarray(gT), cfg.dt, p.weights.omega_b
            )
            ref = -np.linalg.solve(M, np.concatenate([gU[:, 0], gU[:, 1], gT]))
            got = np.concatenate([np.asarray(dU)[:, 0], np.asarray(dU)[:, 1], np.asarray(dT)])
            np.testing.assert_allclose(got, ref, rtol=0, atol=DIRECTION_RTOL * np.abs(ref).max())


def test_two_metric_changes_nothing_where_the_bound_is_inactive():
    cfg = jd.DMPCConfig()
    p = walking_problem(cfg, PUSHES["lateral_0.6"])
    s = dd.init_state(cfg, p)
    m = dd._metrics_at(cfg, p, s, preconditioning.height_tracking_hessian(cfg, p))
    lb = -p.weights.gravity + cfg.accel_margin
    gU, gT = jnp.ones_like(s.U), jnp.ones_like(s.Theta)
    dU, dT = preconditioning.balance_direction(m, gU, gT, cfg.dt, p.weights.omega_b)
    dU2, dT2 = preconditioning.balance_two_metric(
        m, dU, dT, p.z0[2], s.Theta, gT, cfg.dt, lb, p.weights.omega_b
    )
    # the correction is skipped altogether: the same arrays, bit for bit
    np.testing.assert_array_equal(np.asarray(dU2), np.asarray(dU))
    np.testing.assert_array_equal(np.asarray(dT2), np.asarray(dT))


# Where (2) binds the ADMM scheme needs more iterations than max_iter = 50 to reach the
# consensus tolerance: its multiplier step rho = 1e-4 closes the horizontal consensus slowly
# while J^b sits at its float32 resolution (measured: 175 iterations falling, 180 dropping;
# float64 151 and 118; the paper's dual scheme 27 on the falling CoM with its default half
# dual step, 22 with the full one; BENCHMARKS.md).
BOUND_MAX_ITER = 300


# The paper's dual scheme only on the falling CoM: on the stiff dropping state its multipliers
# diverge with either dual step (measured: consensus residual 1.25 after 200 with the full
# step; 300 iterations unconverged and outside the cone with either, 2026-12-20).
@pytest.mark.parametrize(
    "name, scheme", [("falling", "admm"), ("dropping", "admm"), ("falling", "dual")]
)
def test_distributed_matches_centralized_where_constraint_2_binds(name, scheme):
    cfg = jd.DMPCConfig(scheme=scheme, max_iter=BOUND_MAX_ITER)
    with jax.enable_x64(True):
        ref = centralized.solve_jit(cfg, bound_active_problems(cfg, jnp.float64)[name], "11a", 200)
        assert bool(ref.converged)
    p = bound_active_problems(cfg)[name]
    sol = jd.solve_jit(cfg, p)
    acc = jd.preview.preview(p.z0, sol.V, cfg.dt).acc  # the dynamics, not the projector's helper
    lb = float(-p.weights.gravity + cfg.accel_margin)
    # (2) is active at the returned solution: the projection lands on the bound (measured
    # min z'' - lb = 0.0 on all three; the next-lowest step is 8.0 m/s^2 above)
    assert float(jnp.min(acc)) <= lb + ACCEL_ATOL
    assert bool(sol.flags.converged), int(sol.iterations)
    assert abs(float(sol.cost) - float(ref.cost)) <= OBJECTIVE_RTOL * float(ref.cost)
    ru, rv = _consensus(cfg, sol)
    assert ru < CONSENSUS_TOL and rv < CONSENSUS_TOL, (ru, rv)
