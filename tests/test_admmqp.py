"""The ADMM QP solver (jaxdmpc.admmqp) against quadprog, on the null space of the
equalities and with them as rows, and as the whole-body QP's ``solver="admm"``: warm start,
convergence flag, configuration."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from known_problems import kernel_inverse, random_qp

from jaxdmpc import admmqp, ipqp, wbc
from jaxdmpc.errors import ConfigError
from jaxdmpc.linalg import householder_qr

# Random strictly convex QPs in float64, 4000 iterations, error relative to max(1,
# |x_ref|_inf). ADMM converges linearly (the rate of its slowest mode), so the iteration
# count, not float64's precision, bounds the error. Measured (2026-12-16): max 1.1e-12 over
# the eight, residuals 2.1e-14 and 1.1e-11; 1e-9 leaves a margin of 90 over the largest.
F64_TOL = 1e-9
SIZES = [(20, 5, 30), (74, 18, 92)]  # (n, m, p); 74: the whole-body QP's size


_solve = jax.jit(admmqp.solve_qp, static_argnames="iters")
_stacked = jax.jit(admmqp.solve_stacked, static_argnames="iters")


@pytest.mark.parametrize("form", ["null space", "stacked"])
@pytest.mark.parametrize("seed", range(8))
def test_random_qp_float64_reaches_quadprog(seed, form):
    qp = random_qp(seed, *SIZES[seed % 2])
    solve = _solve if form == "null space" else _stacked
    with jax.enable_x64(True):
        r = solve(*(jnp.asarray(a, jnp.float64) for a in qp), iters=4000)
        x = np.asarray(r.x)
    x_ref = wbc.solve_reference(qp)
    assert np.max(np.abs(x - x_ref)) / max(1.0, np.max(np.abs(x_ref))) < F64_TOL
    assert float(r.r_prim) < F64_TOL and float(r.r_dual) < F64_TOL
    n, m, p = SIZES[seed % 2]
    assert r.z.shape == ((p,) if form == "null space" else (m + p,))


@pytest.mark.parametrize("seed", range(4))
def test_random_qp_float64_by_the_explicit_inverse(seed):
    """``factor="inverse"`` (a GPU's path under "auto"): the setup's K^-1 formed explicitly,
    without a Tikhonov term, reaches the same fixed point as the Cholesky path (measured
    max 3.3e-15 over the four, Cholesky 3.4e-15; with linalg.JITTER's term it was 3.3e-7)."""
    qp = random_qp(seed, *SIZES[seed % 2])
    with jax.enable_x64(True):
        r = jax.jit(lambda *a: admmqp.solve_qp(*a, iters=4000, factor="inverse"))(
            *(jnp.asarray(a, jnp.float64) for a in qp)
        )
        x = np.asarray(r.x)
    x_ref = wbc.solve_reference(qp)
    assert np.max(np.abs(x - x_ref)) / max(1.0, np.max(np.abs(x_ref))) < F64_TOL


@pytest.mark.parametrize("inverse", ["library", "gpu kernel"])
def test_float32_explicit_inverse_follows_the_cholesky_path(inverse, monkeypatch):
    """In float32 at the whole-body QP's size (74 variables, 56 on the null space) 400 cold
    iterations by the explicit inverse (the library's, or the Pallas kernel's in Pallas'
    interpreter, as a GPU computes it) reach quadprog's solution as the Cholesky path's do:
    within 2e-6 (measured: Cholesky 4.6e-7, the library's inverse 5.2e-7, the kernel's
    6.1e-7; a margin of 3); ``"auto"`` is ``"cholesky"`` on the CPU, to the bit."""
    if inverse == "gpu kernel":
        monkeypatch.setattr(admmqp, "spd_inverse", kernel_inverse)
    qp = [jnp.asarray(a, jnp.float32) for a in random_qp(3, *SIZES[1])]
    runs = {
        f: jax.jit(lambda *a, f=f: admmqp.solve_qp(*a, iters=400, factor=f))(*qp)
        for f in ("auto", "cholesky", "inverse")
    }
    for a, b in zip(runs["auto"], runs["cholesky"], strict=True):
        np.testing.assert_array_equal(a, b)
    x_ref = wbc.solve_reference(random_qp(3, *SIZES[1]))
    for f in ("cholesky", "inverse"):
        x = np.asarray(runs[f].x, np.float64)
        assert np.max(np.abs(x - x_ref)) / max(1.0, np.max(np.abs(x_ref))) < 2e-6, f


def test_null_space_parametrises_the_equalities_and_keeps_the_cost():
    """x_p + Z u satisfies A x = b for every u, Z spans A's null space orthonormally, and
    the reduced quadratic H, g is the cost along it (up to a constant)."""
    qp = random_qp(5, 20, 5, 30)
    with jax.enable_x64(True):
        ns = ipqp.null_space(*(jnp.asarray(a, jnp.float64) for a in qp[:4]))
        xp, Z, H, g = (np.asarray(a) for a in (ns.xp, ns.Z, ns.H, ns.g))
    Q, c, A, b = (np.asarray(a) for a in qp[:4])
    rng = np.random.default_rng(0)
    u = rng.standard_normal((Z.shape[1], 3))
    x = xp[:, None] + Z @ u
    np.testing.assert_allclose(A @ x, np.repeat(b[:, None], 3, 1), atol=1e-12)
    np.testing.assert_allclose(Z.T @ Z, np.eye(Z.shape[1]), atol=1e-12)
    np.testing.assert_allclose(A @ Z, 0.0, atol=1e-12)
    cost = 0.5 * np.einsum("iu,ij,ju->u", x, Q, x) + c @ x
    reduced = 0.5 * np.einsum("iu,ij,ju->u", u, H, u) + g @ u
    np.testing.assert_allclose(cost - reduced, cost[0] - reduced[0], atol=1e-10)


# householder_qr in float64 against A itself and orthogonality: rounding of m reflections of
# n-vectors, measured 5.6e-15 (74 x 18); float32: 2.1e-6 (A = QR) and 3.0e-7 (QᵀQ = I) on
# the same matrix, bounded by 1e-5 (about 100 ulp at |A| ~ 1).
QR_F64_TOL = 1e-12
QR_F32_TOL = 1e-5


@pytest.mark.parametrize("shape", [(74, 18), (6, 6), (5, 1)])
def test_householder_qr_is_a_complete_qr(shape):
    """linalg.householder_qr: A = QR with Q orthogonal, R upper triangular, in float64 and
    float32, vmapped as alone; R's diagonal equals LAPACK's up to sign."""
    A = np.random.default_rng(shape[0]).standard_normal(shape)
    n, m = shape
    with jax.enable_x64(True):
        Q, R = (np.asarray(a) for a in householder_qr(jnp.asarray(A)))
    np.testing.assert_allclose(Q @ R, A, atol=QR_F64_TOL)
    np.testing.assert_allclose(Q.T @ Q, np.eye(n), atol=QR_F64_TOL)
    assert R.shape == (n, m) and np.all(np.tril(R, -1) == 0.0)
    np.testing.assert_allclose(np.abs(np.diag(R)), np.abs(np.diag(np.linalg.qr(A)[1])),
                               rtol=QR_F64_TOL)  # fmt: skip
    with jax.enable_x64(True):
        Qu, Ru = householder_qr(jnp.asarray(A), unroll=True)
    np.testing.assert_allclose(np.asarray(Qu), Q, atol=QR_F64_TOL)  # the same arithmetic
    np.testing.assert_allclose(np.asarray(Ru), R, atol=QR_F64_TOL)
    A32 = jnp.asarray(np.stack([A, 2.0 * A]), jnp.float32)
    Qb, Rb = jax.vmap(householder_qr)(A32)
    for k in range(2):
        np.testing.assert_allclose(
            np.asarray(Qb[k] @ Rb[k]), np.asarray(A32[k]), atol=2 * QR_F32_TOL
        )
        np.testing.assert_allclose(np.asarray(Qb[k].T @ Qb[k]), np.eye(n), atol=QR_F32_TOL)


def test_householder_qr_has_no_lapack_call_under_vmap():
    """The null space's QR is plain XLA (no custom call: neither the CPU's batched-LAPACK
    deadlock of jaxdmpc.batching nor cuSOLVER's batched geqrf/orgqr, 16.4 ms at batch 8192
    on an H100 against 3.2 ms for this), with either loop form."""
    for unroll in (False, True):
        f = jax.vmap(lambda A, u=unroll: householder_qr(A, unroll=u))
        assert "custom_call" not in jax.jit(f).lower(jnp.zeros((4, 74, 18))).as_text()


def test_householder_qr_passes_a_zero_column():
    """A zero column (rank deficiency) reflects by the identity: no NaN, A = QR still."""
    A = np.random.default_rng(1).standard_normal((8, 3))
    A[:, 1] = 0.0
    with jax.enable_x64(True):
        Q, R = (np.asarray(a) for a in householder_qr(jnp.asarray(A)))
    assert np.all(np.isfinite(Q)) and np.all(np.isfinite(R))
    np.testing.assert_allclose(Q @ R, A, atol=QR_F64_TOL)


def test_null_space_is_the_same_with_either_qr():
    """ipqp.null_space by householder_qr (the default) and by LAPACK (lapack_qr): the same
    particular solution (the least-norm one), the same projector on the null space Z Zᵀ and
    the same reduced problem up to the basis: Zᵀ H Z and Z g agree."""
    qp = random_qp(3, 74, 18, 92)
    with jax.enable_x64(True):
        args = [jnp.asarray(a, jnp.float64) for a in qp[:4]]
        a, b = ipqp.null_space(*args), ipqp.null_space(*args, qr=ipqp.lapack_qr)
        a, b = (jax.tree.map(np.asarray, ns) for ns in (a, b))
    np.testing.assert_allclose(a.xp, b.xp, atol=1e-12)
    np.testing.assert_allclose(a.Z @ a.Z.T, b.Z @ b.Z.T, atol=1e-12)
    np.testing.assert_allclose(a.Z @ a.H @ a.Z.T, b.Z @ b.H @ b.Z.T, atol=1e-9)
    np.testing.assert_allclose(a.Z @ a.g, b.Z @ b.g, atol=1e-9)


def test_two_sided_rows_equal_their_one_sided_pairs():
    """solve_eq_box's ``lo <= Cx <= hi`` (the whole-body QP's torque limits, one row each)
    against solve_qp on the same set written as ``Cx <= hi, -Cx <= -lo`` (float64, 4000
    iterations: both at quadprog's solution)."""
    qp = random_qp(2, 20, 5, 30)
    Q, c, A, b, G, h = qp
    # a lower bound on every row, five of them cutting off the solution without them: between
    # it and a point feasible with a margin (random_qp's h leaves each row a slack >= 0.1)
    x_f = wbc.solve_reference(wbc.QP(np.eye(20), np.zeros(20), A, b, G, h - 0.05))
    gf, gr = G @ x_f, G @ wbc.solve_reference(qp)
    lo = gf - 1.0
    cut = np.flatnonzero(gr < gf - 0.02)[:5]
    assert cut.size == 5
    lo[cut] = 0.5 * (gf[cut] + gr[cut])
    pairs = wbc.QP(Q, c, A, b, np.concatenate([G, -G]), np.concatenate([h, -lo]))
    with jax.enable_x64(True):
        box = jax.jit(admmqp.solve_eq_box, static_argnames="iters")(
            *(jnp.asarray(a, jnp.float64) for a in (Q, c, A, b, G, lo, h)), iters=4000
        )
        one = _solve(*(jnp.asarray(a, jnp.float64) for a in pairs), iters=4000)
    x_ref = wbc.solve_reference(pairs)
    assert np.max(np.abs(np.asarray(box.x) - x_ref)) < F64_TOL * max(1, np.abs(x_ref).max())
    np.testing.assert_allclose(np.asarray(box.x), np.asarray(one.x), atol=1e-9, rtol=0)
    assert np.max(np.abs(G[cut] @ np.asarray(box.x) - lo[cut])) < 1e-6  # the lower bounds bind


def test_contradictory_bounds_do_not_read_as_converged():
    """A row with lo > hi has no solution; z is clipped to hi there, so |Cx - z| alone read
    1e-13 while Cx broke lo by 1.0: r_prim is also the bounds' own violation."""
    Q, c, A, b, G, h = random_qp(0, 20, 5, 30)
    x_ref = wbc.solve_reference(wbc.QP(Q, c, A, b, G, h))
    lo = np.full(30, -np.inf)
    hi = np.asarray(h, float).copy()
    gx = G[0] @ x_ref
    lo[0], hi[0] = gx + 0.5, gx - 0.5
    with jax.enable_x64(True):
        r = jax.jit(admmqp.solve_eq_box, static_argnames="iters")(
            *(jnp.asarray(a, jnp.float64) for a in (Q, c, A, b, G, lo, hi)), iters=2000
        )
    broken = max(lo[0] - G[0] @ np.asarray(r.x), G[0] @ np.asarray(r.x) - hi[0])
    assert broken > 0.4 and float(r.r_prim) >= broken - 1e-12
    assert bool(r.infeasible)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_primal_infeasibility_certificate(dtype):
    """OSQP's certificate (admmqp.primal_infeasible): random QPs whose rows 0 and 1 say
    ``g x <= g x* - 0.5`` and ``g x >= g x* + 0.5`` (x* the QP's solution without them) have
    no solution; after 2000 iterations every one of 8 is certified, and the same QPs with
    their rows as drawn (feasible) never are, neither after 40 iterations nor after 2000.
    40 cold iterations certify none: the multipliers' direction has not settled (measured
    2026-12-21: |C^T dy| 1.1e-3 of |C| |dy| at 40, 5e-6 at 160, 9e-11 at 400 on seed 0)."""
    solve = jax.jit(admmqp.solve_eq_box, static_argnames="iters")
    found = []
    with jax.enable_x64(dtype == jnp.float64):
        for seed in range(8):
            Q, c, A, b, G, h = random_qp(seed, 20, 5, 30)
            lo, hi = np.full(30, -np.inf), np.asarray(h, float).copy()
            feasible = [jnp.asarray(a, dtype) for a in (Q, c, A, b, G, lo, hi)]
            for iters in (40, 2000):
                r = solve(*feasible, iters=iters)
                assert not bool(r.infeasible), (seed, iters)
            gx = G[0] @ wbc.solve_reference(wbc.QP(Q, c, A, b, G, h))
            G2, hi2 = G.copy(), hi.copy()
            G2[1] = -G[0]
            hi2[0], hi2[1] = gx - 0.5, -(gx + 0.5)
            bad = [jnp.asarray(a, dtype) for a in (Q, c, A, b, G2, lo, hi2)]
            found.append(
                (bool(solve(*bad, iters=40).infeasible), bool(solve(*bad, iters=2000).infeasible))
            )
            assert float(solve(*bad, iters=2000).r_prim) > 0.4  # the gap's half: no solution
    assert found == [(False, True)] * 8


def test_warm_start_from_the_solution_stays_there_and_saves_iterations():
    qp = wbc.QP(*(jnp.asarray(a, jnp.float32) for a in random_qp(3, *SIZES[1])))
    x_ref = wbc.solve_reference(qp)
    full = _solve(*qp, iters=2000)
    again = _solve(*qp, iters=5, warm=(full.z, full.y))
    np.testing.assert_allclose(np.asarray(again.x), np.asarray(full.x), atol=1e-4)
    # a warm start near the solution beats a cold start of the same length (in the primal
    # residual); 2000 float32 iterations reach quadprog's x (measured 1.7e-6; 1e-4 allows
    # float32 rounding on another CPU)
    cold = _solve(*qp, iters=50)
    near = _solve(*qp, iters=50, warm=(full.z * 1.01, full.y * 1.01))
    assert float(near.r_prim) < 0.1 * float(cold.r_prim)
    assert np.max(np.abs(np.asarray(full.x) - x_ref)) < 1e-4
    # no warm start is the cold start (one entry per inequality row)
    z0, y0 = admmqp.cold_start(92)
    np.testing.assert_array_equal(_solve(*qp, iters=50, warm=(z0, y0)).x, cold.x)


def test_vmap_traces():
    qps = [wbc.QP(*(jnp.asarray(a, jnp.float32) for a in random_qp(s, 20, 5, 30))) for s in (0, 1)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *qps)
    out = jax.vmap(lambda *q: admmqp.solve_qp(*q, iters=10))(*batch)
    assert out.x.shape == (2, 20) and out.z.shape == (2, 30) and out.r_prim.shape == (2,)


def test_wbc_admm_config_and_warm_start_shapes():
    assert "admm" in wbc.SOLVERS and wbc.WBCConfig().solver == "nullspace"
    cfg = wbc.WBCConfig(solver="admm")
    assert (cfg.admm_iter, cfg.admm_rho, cfg.admm_tol) == (40, 0.03, 1e-3)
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
    assert _wbc_config("nullspace/cholesky") == wbc.WBCConfig(factor="cholesky")
    assert _wbc_config("admm:40/inverse") == wbc.WBCConfig(
        solver="admm", admm_iter=40, factor="inverse"
    )
    for bad, field in (("admm:x", "wbc_solvers"), ("ipqp:3", "wbc_solvers"),
                       ("admm:\u00b2", "wbc_solvers"), ("admm:0", "wbc.admm_iter"),
                       ("nullspace:0", "wbc.max_iter"), ("foo", "wbc.solver"),
                       ("admm/lu", "wbc_solvers"), ("admm:40/", "wbc_solvers"),
                       ("foo/inverse", "wbc.solver")):  # fmt: skip
        with pytest.raises(ConfigError) as info:
            _wbc_config(bad)
        assert info.value.field == field


@pytest.mark.timeout(420)  # initial_data compiles ~70 s, measure ~40 s
def test_wbc_admm_warm_matches_quadprog_on_the_standing_qp():
    """The standing iCub's QP with a 1 cm CoM offset: the default iterations from a cold
    start, and 5 iterations after three solves each warm-started from the last (as the
    closed loop does from the previous step), converge and agree with quadprog within the
    closed-loop tests' tolerance (2e-3 of the largest joint acceleration)."""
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
    # admm_form: the equalities kept as (A, b), to be eliminated; then each torque limit's
    # one-sided pair of build_qp (G's rows [:nu] and [nu:2nu], the second the negated first)
    # as one two-sided row, then the pyramid rows unchanged: the same feasible set, so the
    # same QP
    nu = idx.nu
    np.testing.assert_array_equal(qp.G[nu : 2 * nu], -qp.G[:nu])
    Q, c, A, b, C, lo, hi = wbc.admm_form(qp, nu)
    assert C.shape[0] == wbc.n_admm_rows(idx) == p - nu
    assert Q is qp.Q and c is qp.c and A is qp.A and b is qp.b
    np.testing.assert_array_equal(C, jnp.concatenate([qp.G[:nu], qp.G[2 * nu :]]))
    np.testing.assert_array_equal(lo[:nu], -qp.h[nu : 2 * nu])
    np.testing.assert_array_equal(hi[:nu], qp.h[:nu])
    assert bool(jnp.all(lo[:nu] < hi[:nu]))
    np.testing.assert_array_equal(hi[nu:], qp.h[2 * nu :])
    assert bool(jnp.all(lo[nu:] == -jnp.inf))
    qdd_ref = wbc.solve_reference(qp)[: idx.nv]
    scale = float(np.max(np.abs(qdd_ref)))

    def close(res):
        np.testing.assert_allclose(res.qdd, qdd_ref, atol=2e-3 * scale, rtol=0)

    # the default 40 iterations converge from a cold start here (measured: qdd 1.3e-4 off)
    first = wbc.solve(cfg, idx, meas, tgt, q_post, mu, wbc.cold_start(idx))
    assert bool(first.finite) and bool(first.converged) and int(first.iterations) == 40
    assert first.warm[0].shape == first.warm[1].shape == (wbc.n_admm_rows(idx),)
    close(first)
    # 5 do not (measured: r_prim 6.7e-2, qdd 4.7e-2 off); three more control steps of the
    # same QP, each warm-started from the last, do (measured: r_prim 2.0e-4, qdd 3.0e-4 off)
    cfg5 = dataclasses.replace(cfg, admm_iter=5)
    res = wbc.solve(cfg5, idx, meas, tgt, q_post, mu, wbc.cold_start(idx))
    assert not bool(res.converged)
    for _ in range(3):
        res = wbc.solve(cfg5, idx, meas, tgt, q_post, mu, res.warm)
    assert bool(res.finite) and bool(res.converged) and int(res.iterations) == 5
    close(res)
    assert wbc.solve(wbc.WBCConfig(), idx, meas, tgt, q_post, mu).warm is None
    # a non-finite QP (NaN targets: the closed loop's safe mode) hands on the warm start it
    # was given, not the cold start (zeros), so the next finite QP starts warm
    bad = wbc.solve(cfg, idx, meas, tgt._replace(com=tgt.com * jnp.nan), q_post, mu, res.warm)
    assert not bool(bad.finite) and not bool(bad.converged)
    for got, want in zip(bad.warm, res.warm, strict=True):
        np.testing.assert_array_equal(got, want)
    assert float(jnp.abs(res.warm[1]).max()) > 0  # not the zeros of a cold start
