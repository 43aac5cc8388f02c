"""The ADMM QP solver (jaxdmpc.admmqp) against quadprog, and as the whole-body QP's
``solver="admm"``: warm start, convergence flag, configuration."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from known_problems import random_qp

from jaxdmpc import admmqp, wbc
from jaxdmpc.errors import ConfigError

# Random strictly convex QPs in float64, 4000 iterations, error relative to max(1,
# |x_ref|_inf). ADMM converges linearly (the rate of its slowest mode), so the iteration
# count, not float64's precision, bounds the error. Measured (2026-12-16): max 1.1e-12 over
# the eight, residuals 2.1e-14 and 1.1e-11; 1e-9 leaves a margin of 90 over the largest.
F64_TOL = 1e-9
SIZES = [(20, 5, 30), (74, 18, 92)]  # (n, m, p); 74: the whole-body QP's size


_solve = jax.jit(admmqp.solve_qp, static_argnames="iters")


@pytest.mark.parametrize("seed", range(8))
def test_random_qp_float64_reaches_quadprog(seed):
    qp = random_qp(seed, *SIZES[seed % 2])
    with jax.enable_x64(True):
        r = _solve(*(jnp.asarray(a, jnp.float64) for a in qp), iters=4000)
        x = np.asarray(r.x)
    x_ref = wbc.solve_reference(qp)
    assert np.max(np.abs(x - x_ref)) / max(1.0, np.max(np.abs(x_ref))) < F64_TOL
    assert float(r.r_prim) < F64_TOL and float(r.r_dual) < F64_TOL


def test_warm_start_from_the_solution_stays_there_and_saves_iterations():
    qp = wbc.QP(*(jnp.asarray(a, jnp.float32) for a in random_qp(3, *SIZES[1])))
    x_ref = wbc.solve_reference(qp)
    full = _solve(*qp, iters=2000)
    again = _solve(*qp, iters=5, warm=(full.z, full.y))
    np.testing.assert_allclose(np.asarray(again.x), np.asarray(full.x), atol=1e-4)
    # a warm start near the solution beats a cold start of the same length (in the primal
    # residual: x itself is within float32's floor, ~2e-3 of quadprog's here, either way)
    cold = _solve(*qp, iters=50)
    near = _solve(*qp, iters=50, warm=(full.z * 1.01, full.y * 1.01))
    assert float(near.r_prim) < 0.1 * float(cold.r_prim)
    assert np.max(np.abs(np.asarray(full.x) - x_ref)) < 5e-3
    # no warm start is the cold start
    z0, y0 = admmqp.cold_start(18, 92)
    np.testing.assert_array_equal(_solve(*qp, iters=50, warm=(z0, y0)).x, cold.x)


def test_vmap_traces():
    qps = [wbc.QP(*(jnp.asarray(a, jnp.float32) for a in random_qp(s, 20, 5, 30))) for s in (0, 1)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *qps)
    out = jax.vmap(lambda *q: admmqp.solve_qp(*q, iters=10))(*batch)
    assert out.x.shape == (2, 20) and out.z.shape == (2, 35) and out.r_prim.shape == (2,)


def test_wbc_admm_config_and_warm_start_shapes():
    assert "admm" in wbc.SOLVERS and wbc.WBCConfig().solver == "nullspace"
    cfg = wbc.WBCConfig(solver="admm")
    assert (cfg.admm_iter, cfg.admm_rho, cfg.admm_tol) == (50, 0.1, 1e-3)
    for field, bad in (("admm_iter", 0), ("admm_iter", 2.5), ("admm_rho", 0.0),
                       ("admm_tol", -1.0), ("admm_rho", float("nan"))):  # fmt: skip
        with pytest.raises(ConfigError) as info:
            dataclasses.replace(cfg, **{field: bad})
        assert info.value.field == f"wbc.{field}" and f"wbc.{field}" in str(info.value)


def test_bench_rollout_names_an_iteration_count():
    from jaxdmpc.benchmarks.rollout import _wbc_config

    assert _wbc_config("admm:40") == wbc.WBCConfig(solver="admm", admm_iter=40)
    assert _wbc_config("nullspace") == wbc.WBCConfig(solver="nullspace")
    assert _wbc_config("nullspace:8") == wbc.WBCConfig(solver="nullspace", max_iter=8)
    for bad, field in (("admm:x", "wbc_solvers"), ("ipqp:3", "wbc_solvers"),
                       ("admm:\u00b2", "wbc_solvers"), ("admm:0", "wbc.admm_iter"),
                       ("nullspace:0", "wbc.max_iter"), ("foo", "wbc.solver")):  # fmt: skip
        with pytest.raises(ConfigError) as info:
            _wbc_config(bad)
        assert info.value.field == field


@pytest.mark.timeout(420)  # initial_data compiles ~70 s, measure ~40 s
def test_wbc_admm_warm_matches_quadprog_on_the_standing_qp():
    """The standing iCub's QP with a 1 cm CoM offset: cold 50 iterations are not converged,
    warm-started from them (as the closed loop does from the previous step) they are, and
    agree with quadprog within the closed-loop tests' tolerance (2e-3 of the largest joint
    acceleration)."""
    from jaxdmpc.benchmarks.states import standing_wbc_inputs

    robot, _, meas, tgt, q_post = standing_wbc_inputs(wbc.WBCConfig())
    com = np.asarray(tgt.com).copy()
    com[0, :2] += 0.01
    tgt = tgt._replace(com=jnp.asarray(com))
    idx, mu = robot.idx, jnp.asarray(0.5, jnp.float32)
    cfg = wbc.WBCConfig(solver="admm")
    m, p = wbc.n_constraints(idx)
    with jax.numpy_rank_promotion("allow"):
        qp, _, _ = wbc.build_qp(cfg, idx, meas, tgt, q_post, mu)
        assert (qp.A.shape[0], qp.G.shape[0]) == (m, p)
    # admm_form's rows: the equalities, then each torque limit's one-sided pair of build_qp
    # (G's rows [:nu] and [nu:2nu], the second the negated first) as one two-sided row, then
    # the pyramid rows unchanged: the same feasible set, so the same QP
    nu = idx.nu
    np.testing.assert_array_equal(qp.G[nu : 2 * nu], -qp.G[:nu])
    Q, c, C, lo, hi = wbc.admm_form(qp, nu)
    assert C.shape[0] == wbc.n_admm_rows(idx) == m + p - nu
    np.testing.assert_array_equal(C, jnp.concatenate([qp.A, qp.G[:nu], qp.G[2 * nu :]]))
    np.testing.assert_array_equal(lo[:m], qp.b)
    np.testing.assert_array_equal(hi[:m], qp.b)
    np.testing.assert_array_equal(lo[m : m + nu], -qp.h[nu : 2 * nu])
    np.testing.assert_array_equal(hi[m : m + nu], qp.h[:nu])
    assert bool(jnp.all(lo[m:m + nu] < hi[m:m + nu]))  # fmt: skip
    np.testing.assert_array_equal(hi[m + nu :], qp.h[2 * nu :])
    assert bool(jnp.all(lo[m + nu :] == -jnp.inf))
    assert Q is qp.Q and c is qp.c
    first = wbc.solve(cfg, idx, meas, tgt, q_post, mu, wbc.cold_start(idx))
    res = first
    for _ in range(3):  # three more control steps of the same QP
        res = wbc.solve(cfg, idx, meas, tgt, q_post, mu, res.warm)
    assert res.warm[0].shape == (wbc.n_admm_rows(idx),)
    assert bool(res.finite)
    assert bool(res.converged) and int(res.iterations) == cfg.admm_iter
    qdd_ref = wbc.solve_reference(qp)[: idx.nv]
    scale = float(np.max(np.abs(qdd_ref)))
    np.testing.assert_allclose(res.qdd, qdd_ref, atol=2e-3 * scale, rtol=0)
    assert wbc.solve(wbc.WBCConfig(), idx, meas, tgt, q_post, mu).warm is None
