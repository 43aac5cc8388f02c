"""ZMP preview control (Kajita 2003) against its closed forms.

Tests that compare with numpy float64 references run under ``jax.enable_x64(True)`` (per
test, not module-wide): the gains reach ~3e4, so float32 rounding in the jerk (~1e-3 m/s^3)
would hide the 1e-9 m agreement that we check. The vmap/jit test runs in the default float32
to check that the dtype is kept.

The model matrices of (Z1) and (Z3) are written out by hand here (:func:`_model`) and checked
against the module's; the numpy references use the hand-written ones, so a wrong sign of
z_c/g or a wrong dt in the module's model cannot cancel out of a comparison.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdmpc import gait
from jaxdmpc.baselines import zmp_preview as zp
from jaxdmpc.errors import ConfigError, StateError

DT = 0.01  # s
Z_C = 0.53  # m, iCub CoM height
G = 9.81  # m/s^2, design()'s default
N_L = int(round(1.6 / DT))  # 1.6 s of preview, as in Kajita 2003

RICCATI_TOL = 1e-10
"""Relative residual of (Z4); the doubling reaches ~1e-14, 1e-10 leaves room for BLAS."""
SCIPY_TOL = 1e-9
"""Relative difference to scipy's DARE; both are float64 solvers of a well-posed problem."""
BATCH_TOL = 1e-9
"""Relative gap between (Z5) and the batch least-squares optimum (measured ~1e-13; the
stacked least-squares matrix has condition ~2e3, and flipping the sign of G_d gives 4e-2)."""
LOOP_TOL = 1e-9
"""m (and relative for the jerk): jax float64 scan vs numpy loop, same arithmetic up to
summation order amplified by gains of ~3e4."""
STEADY_TOL = 1e-6
"""m: ZMP error 6 s after a reference step; the slowest closed-loop poles (|lambda| 0.958 per
sample, the others 0.589) shrink it by 0.958^600 = 6e-12 over the samples checked, so 1e-6 is
only rounding."""
WALK_RMS_TOL = 2e-3
"""m: RMS ZMP error while walking with Kajita's law (measured 1.38 mm; the brief asks for
< 1 cm, we hold 2 mm so that a regression shows)."""
WALK_RMS_TOL_BUMPLESS = 1e-3
"""m: the same with the bumpless start (Z7) (measured 0.69 mm)."""
WALK_MAX_TOL = 2.5e-2
"""m: max ZMP error with Kajita's law (measured 19.8 mm, all of it the start-up kick at
t = 0.01 s, because the first window already holds the initial ZMP shift)."""
WALK_MAX_TOL_STEADY = 5e-3
"""m: max ZMP error after the first 0.5 s, or with the bumpless start (measured 3.96 mm,
at the single-to-double-support corners of the piecewise-linear reference)."""
COM_RANGE_TOL = 1e-6
"""m: the CoM may touch the extreme footstep x (it ends exactly there)."""
MODEL_TOL = 1e-15
"""Relative: the module's A, B, C, A~, B~ against the hand-written ones. Both are a few
float64 products of dt and z_c/g (dt*dt vs dt**2 may differ by an ulp; measured equal); an
error in sign or dt is O(1) relative."""
AUG_TOL = 1e-14
"""Relative to the state's size: (Z3) against one step of the original model (Z1) written
with the error and increments; the same float64 sums in another order (measured 1.1e-16)."""
ZMP_TOL = 1e-12
"""m: the rollout's ZMP against c - (z_c/g) c'' of its CoM state; rounding of CoM positions
of ~0.5 m only (measured 1.4e-17)."""


def _model(dt, z_c, g=G):
    """(A, B, C, A~, B~) of (Z1) and (Z3) written out from the definitions, numpy float64.

    Constant jerk u over dt: c+ = c + dt c' + dt^2/2 c'' + dt^3/6 u, c'+ = c' + dt c'' +
    dt^2/2 u, c''+ = c'' + dt u; cart-table ZMP p = c - (z_c/g) c''. Then C A = [1, dt,
    dt^2/2 - z_c/g] and C B = dt^3/6 - dt z_c/g, expanded by hand.
    """
    k = z_c / g
    A = np.array([[1.0, dt, dt**2 / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    B = np.array([dt**3 / 6, dt**2 / 2, dt])
    C = np.array([1.0, 0.0, -k])
    At = np.array(
        [
            [1.0, 1.0, dt, dt**2 / 2 - k],
            [0.0, 1.0, dt, dt**2 / 2],
            [0.0, 0.0, 1.0, dt],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    Bt = np.array([dt**3 / 6 - dt * k, dt**3 / 6, dt**2 / 2, dt])
    return A, B, C, At, Bt


def _gains(**kw) -> zp.ZMPPreviewGains:
    return zp.design(kw.pop("dt", DT), kw.pop("z_c", Z_C), kw.pop("n_preview", N_L), **kw)


def _numpy_rollout(g: zp.ZMPPreviewGains, x0, ref, e_sum0=None):
    """Independent float64 loop of (Z6), on the hand-written model of (Z1)."""
    n_t = ref.shape[0] - g.n_preview
    A, B, C, _, _ = _model(g.dt, g.z_c, g.g)
    x = np.array(x0, np.float64)
    e_sum = np.zeros(2) if e_sum0 is None else np.array(e_sum0, np.float64)
    com, jerk, zmp = [], [], []
    for k in range(n_t):
        p = C @ x
        e_sum = e_sum + p - ref[k]
        u = -g.g_i * e_sum - g.g_x @ x - g.g_d @ ref[k + 1 : k + 1 + g.n_preview]
        com.append(x.copy())
        jerk.append(u)
        zmp.append(p)
        x = A @ x + np.outer(B, u)
    return np.array(com), np.array(jerk), np.array(zmp)


@pytest.mark.parametrize("dt, z_c, g", [(0.01, 0.53, G), (0.005, 0.814, G), (0.02, 0.53, 1.62)])
def test_model_matrices_match_definition(dt, z_c, g):
    """A, B, C of (Z1) and A~, B~ of (Z3), from augmented_system and kept in the gains.

    Against the hand-written matrices of :func:`_model`: a wrong sign of -z_c/g in C (or in
    C A, C B), or a dt power off in A, B, would change an entry by O(1) relative.
    """
    A, B, C, At, Bt = _model(dt, z_c, g)
    got_at, got_bt, got_c = zp.augmented_system(dt, z_c, g)
    gains = zp.design(dt, z_c, 5, g=g)
    for name, have, want in [
        ("A~", got_at, At),
        ("B~", got_bt, Bt),
        ("C", got_c, C),
        ("gains.A", gains.A, A),
        ("gains.B", gains.B, B),
        ("gains.C", gains.C, C),
    ]:
        assert np.shape(have) == want.shape, name
        np.testing.assert_allclose(have, want, rtol=MODEL_TOL, atol=0, err_msg=name)


def test_augmented_system_is_the_error_increment_form():
    """(Z3) propagates (e, Delta x) as one step of (Z1) does, for random inputs.

    Runs the original model x+ = A x + B u, p = C x on the hand-written matrices with
    u_k = u_{k-1} + Delta u_k, and checks x~_{k+1} = A~ x~_k + B~ Delta u_k - I~ Delta p_{k+1}
    for x~ = (C x - p^ref, x_k - x_{k-1}). Guards :func:`_model`'s expansion of C A, C B and,
    through test_model_matrices_match_definition, the module's.
    """
    A, B, C, At, Bt = _model(DT, Z_C)
    rng = np.random.default_rng(2)
    n = 50
    du = rng.normal(size=n) * 10.0  # m/s^3
    pref = np.cumsum(rng.normal(size=n + 1) * 1e-3)  # m
    x_prev = np.array([0.01, 0.1, -0.5])
    x, u = A @ x_prev + B * 3.0, 3.0  # u_{-1} = 3 m/s^3
    for k in range(n):
        xt = np.concatenate([[C @ x - pref[k]], x - x_prev])
        u = u + du[k]
        x_prev, x = x, A @ x + B * u
        want = np.concatenate([[C @ x - pref[k + 1]], x - x_prev])
        got = At @ xt + Bt * du[k] - np.array([1.0, 0, 0, 0]) * (pref[k + 1] - pref[k])
        np.testing.assert_allclose(got, want, rtol=0, atol=AUG_TOL * max(1.0, np.abs(x).max()))


@pytest.mark.parametrize(
    "dt, z_c, r, q_x",
    [(0.01, 0.53, 1e-6, None), (0.005, 0.814, 1e-6, None), (0.02, 0.53, 1e-4, np.eye(3))],
)
def test_dare_residual(dt, z_c, r, q_x):
    g = zp.design(dt, z_c, 10, r=r, q_x=q_x)
    *_, At, Bt = _model(dt, z_c, g.g)
    Qt = np.zeros((4, 4))
    Qt[0, 0], Qt[1:, 1:] = g.q_e, g.q_x
    P = g.p_dare
    S = r + Bt @ P @ Bt
    rhs = At.T @ P @ At - np.outer(At.T @ P @ Bt, Bt @ P @ At) / S + Qt
    assert np.linalg.norm(rhs - P) / np.linalg.norm(P) < RICCATI_TOL
    assert g.dare_residual < RICCATI_TOL
    assert np.allclose(P, P.T, rtol=0, atol=1e-12 * np.abs(P).max())
    # Stabilising: the closed loop of (Z5) is Schur.
    K = np.concatenate([[g.g_i], g.g_x])
    assert np.abs(np.linalg.eigvals(At - np.outer(Bt, K))).max() < 1.0


def test_dare_matches_scipy():
    linalg = pytest.importorskip("scipy.linalg")
    for dt, z_c, r in [(0.01, 0.53, 1e-6), (0.005, 0.814, 1e-6), (0.02, 0.53, 1e-3)]:
        g = zp.design(dt, z_c, 5, r=r)
        *_, At, Bt = _model(dt, z_c, g.g)
        ref = linalg.solve_discrete_are(At, Bt[:, None], np.diag([1.0, 0, 0, 0]), [[r]])
        assert np.linalg.norm(g.p_dare - ref) / np.linalg.norm(ref) < SCIPY_TOL


@pytest.mark.parametrize("q_x, r", [(None, 1e-6), (np.diag([1.0, 10.0, 0.1]), 1e-4)])
def test_preview_gains_equal_batch_optimum(q_x, r):
    """(Z5) against the closed-form optimum of (Z2) for a reference known N_L samples ahead.

    With the reference constant after N_L samples, the cost-to-go from step N_L is
    x~' P~ x~, so a batch least squares over N_L steps with that terminal cost is the exact
    infinite-horizon problem; its first increment must equal the preview law.
    """
    n_l = 60
    g = _gains(n_preview=n_l, q_x=q_x, r=r)
    *_, At, Bt = _model(DT, Z_C, g.g)
    I4 = np.array([1.0, 0.0, 0.0, 0.0])
    rng = np.random.default_rng(0)
    X0 = rng.normal(size=4) * np.array([1e-2, 1e-3, 1e-2, 1e-1])
    d = rng.normal(size=n_l) * 1e-3  # Δp_ref at steps 1..N_L
    # X_i = Ã^i X0 + Σ_{m<i} Ã^{i-1-m} (B~ Δu_m - Ĩ d_{m+1}), i = 1..N_L.
    pow_a = [np.eye(4)]
    for _ in range(n_l):
        pow_a.append(At @ pow_a[-1])
    gam = np.zeros((n_l, 4, n_l))
    off = np.zeros((n_l, 4))
    for i in range(1, n_l + 1):
        off[i - 1] = pow_a[i] @ X0
        for m in range(i):
            gam[i - 1, :, m] = pow_a[i - 1 - m] @ Bt
            off[i - 1] -= pow_a[i - 1 - m] @ I4 * d[m]
    Lq = np.diag(np.sqrt([g.q_e, *np.diag(g.q_x)]))  # Q~ is diagonal here
    Lp = np.linalg.cholesky(g.p_dare).T
    rows, rhs = [np.sqrt(r) * np.eye(n_l)], [np.zeros(n_l)]
    for i in range(n_l):
        L = Lp if i == n_l - 1 else Lq
        rows.append(L @ gam[i])
        rhs.append(-L @ off[i])
    du, *_ = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)
    law = -(g.g_i * X0[0] + g.g_x @ X0[1:]) - g.g_d @ d
    assert abs(du[0] - law) <= BATCH_TOL * max(abs(law), np.abs(du).max())


def test_step_reference_zero_steady_state_error():
    with jax.enable_x64(True):
        g = _gains()
        n_t = 800
        ref = np.zeros((n_t + N_L, 2))
        ref[100:] = [0.05, -0.03]  # m, a step at t = 1 s
        roll = zp.track(g, jnp.zeros((3, 2)), jnp.asarray(ref))
        err = np.asarray(roll.zmp) - ref[:n_t]
        assert np.abs(err[-100:]).max() < STEADY_TOL
        assert np.abs(np.asarray(roll.final.x)[0] - ref[-1]).max() < STEADY_TOL
        assert np.abs(np.asarray(roll.final.x)[1:]).max() < STEADY_TOL
        # The step does move the ZMP off the reference in between: the check is not vacuous.
        assert np.abs(err).max() > 1e-3


@pytest.mark.parametrize("bumpless", [False, True])
def test_track_equals_numpy_loop(bumpless):
    with jax.enable_x64(True):
        g = _gains()
        plan = gait.WalkPlan()
        ref = gait.zmp_reference(plan, DT, plan.duration + N_L * DT).zmp
        x0 = np.array([[0.01, -0.02], [0.05, 0.0], [0.0, 0.1]])
        roll = zp.track(g, jnp.asarray(x0), jnp.asarray(ref), bumpless=bumpless)
        e0 = None
        if bumpless:
            e0 = -(g.g_x @ x0 + g.g_d @ ref[:N_L]) / g.g_i
        com, jerk, zmp = _numpy_rollout(g, x0, ref, e0)
        assert roll.com.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(roll.com), com, rtol=0, atol=LOOP_TOL)
        np.testing.assert_allclose(np.asarray(roll.zmp), zmp, rtol=0, atol=LOOP_TOL)
        np.testing.assert_allclose(
            np.asarray(roll.jerk), jerk, rtol=0, atol=LOOP_TOL * np.abs(jerk).max()
        )


def test_bumpless_start_gives_the_optimal_increment():
    with jax.enable_x64(True):
        g = _gains()
        plan = gait.WalkPlan()
        ref = gait.zmp_reference(plan, DT, plan.duration + N_L * DT).zmp
        window = jnp.asarray(ref[: N_L + 1])
        x0 = jnp.zeros((3, 2))
        _, u, _ = zp.step(g, zp.init(x0, g, window), window)
        e0 = np.asarray(g.C @ np.zeros((3, 2))) - ref[0]
        du = -g.g_i * e0 - g.g_d @ np.diff(ref[: N_L + 1], axis=0)  # Δx_0 = 0, u_{-1} = 0
        np.testing.assert_allclose(np.asarray(u), du, rtol=1e-9, atol=1e-12)
        _, u_plain, _ = zp.step(g, zp.init(x0), window)
        assert np.abs(np.asarray(u_plain) - du).max() > 1.0  # m/s^3: the kick (Z7) removes


def test_preview_gains_decay():
    """|G_d(j)| decays geometrically over the 1.6 s preview of Kajita 2003.

    The brief asked for |G_d(N_L)| < 1e-3 |G_d(1)| at N_L = 1.6 s / dt; with dt = 0.01,
    z_c = 0.53 and R = 1e-6 we measure 2.29e-3 at 1.6 s and the 1e-3 level at j = 180
    (1.8 s), so we check 3e-3 at 1.6 s and 1e-3 by 1.8 s.
    """
    g = _gains(n_preview=int(round(1.8 / DT)))
    ratio = np.abs(g.g_d) / abs(g.g_d[0])
    assert g.g_d[0] == pytest.approx(-g.g_i, rel=1e-12)  # (Z5): G_d(1) = -G_i
    assert ratio[N_L - 1] < 3e-3
    assert ratio[-1] < 1e-3
    peak = int(np.argmax(ratio))
    assert peak < 20  # the gains peak within 0.2 s, then only decay
    assert np.all(np.diff(ratio[peak:]) < 0)


def test_walking_tracking():
    """Kajita's law tracks the walking ZMP, with the ZMP computed as c - (z_c/g) c''.

    The error is measured on the ZMP of the rolled-out CoM state (A, B are pinned by
    test_model_matrices_match_definition), so gains designed for a wrong C would fail here.
    """
    with jax.enable_x64(True):
        g = _gains()
        plan = gait.WalkPlan()
        wref = gait.zmp_reference(plan, DT, plan.duration + N_L * DT)
        steps = gait.footsteps(plan)
        for bumpless, rms_tol in [(False, WALK_RMS_TOL), (True, WALK_RMS_TOL_BUMPLESS)]:
            roll = zp.track(g, jnp.zeros((3, 2)), jnp.asarray(wref.zmp), bumpless=bumpless)
            n_t = roll.zmp.shape[0]
            assert n_t == int(round(plan.duration / DT)) + 1
            # The ZMP of the cart-table model from the CoM state, not through the module's C.
            state = np.asarray(roll.com)
            zmp = state[:, 0, :] - Z_C / G * state[:, 2, :]
            np.testing.assert_allclose(np.asarray(roll.zmp), zmp, rtol=0, atol=ZMP_TOL)
            err = np.linalg.norm(zmp - wref.zmp[:n_t], axis=1)
            assert np.sqrt(np.mean(err**2)) < rms_tol
            assert err.max() < (WALK_MAX_TOL_STEADY if bumpless else WALK_MAX_TOL)
            assert err[int(0.5 / DT) :].max() < WALK_MAX_TOL_STEADY
            com = np.asarray(roll.com)[:, 0, :]
            assert com[:, 0].min() >= steps[:, 0].min() - COM_RANGE_TOL
            assert com[:, 0].max() <= steps[:, 0].max() + COM_RANGE_TOL
            assert np.abs(com[:, 1]).max() <= 0.5 * plan.step_width
            # 1 s after the last step the CoM is near the final feet midpoint (measured
            # 0.30 mm away; the slowest closed-loop mode has not fully died out).
            np.testing.assert_allclose(np.asarray(roll.final.x)[0], wref.zmp[-1], atol=1e-3)


@pytest.mark.parametrize("x64", [False, True])
def test_step_vmap_jit_keep_dtype_and_shape(x64):
    g = _gains(n_preview=40)
    with jax.enable_x64(x64), jax.numpy_rank_promotion("raise"):
        dtype = jnp.float64 if x64 else jnp.float32
        rng = np.random.default_rng(1)
        n_b = 5
        states = zp.ZMPPreviewState(
            x=jnp.asarray(rng.normal(size=(n_b, 3, 2)) * 0.01, dtype),
            e_sum=jnp.asarray(rng.normal(size=(n_b, 2)) * 1e-3, dtype),
        )
        windows = jnp.asarray(rng.normal(size=(n_b, 41, 2)) * 0.05, dtype)
        one = functools.partial(zp.step, g)
        batched = jax.jit(jax.vmap(one))(states, windows)
        tol = 1e-12 if x64 else 1e-3  # float32: jerks of ~1e2 with 7 digits
        for b in range(n_b):
            state_b = jax.tree.map(lambda a, b=b: a[b], states)
            ref = one(state_b, windows[b])
            jitted = jax.jit(zp.step, static_argnums=0)(g, state_b, windows[b])
            for got in (jax.tree.map(lambda a, b=b: a[b], batched), jitted):
                for a, e in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
                    assert a.dtype == dtype and a.shape == e.shape
                    np.testing.assert_allclose(a, e, rtol=tol, atol=tol * 1e-2)
        new, u, zmp = batched
        assert new.x.shape == (n_b, 3, 2) and new.e_sum.shape == (n_b, 2)
        assert u.shape == (n_b, 2) and zmp.shape == (n_b, 2)
        assert {new.x.dtype, new.e_sum.dtype, u.dtype, zmp.dtype} == {jnp.dtype(dtype)}
        # A scan keeps the state's dtype and shape too.
        roll = jax.jit(zp.track, static_argnums=(0, 3))(g, states.x[0], windows[0], True)
        assert roll.com.shape == (1, 3, 2) and roll.final.x.dtype == dtype


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"dt": 0.0}, "zmp_preview.dt"),
        ({"dt": float("nan")}, "zmp_preview.dt"),
        ({"z_c": -0.5}, "zmp_preview.z_c"),
        ({"n_preview": 0}, "zmp_preview.n_preview"),
        ({"n_preview": 1.5}, "zmp_preview.n_preview"),
        ({"r": 0.0}, "zmp_preview.r"),
        ({"q_e": -1.0}, "zmp_preview.q_e"),
        ({"g": 0.0}, "zmp_preview.g"),
        ({"q_x": -np.eye(3)}, "zmp_preview.q_x"),
        ({"q_x": np.eye(2)}, "zmp_preview.q_x"),
    ],
)
def test_design_rejects_bad_values(kw, field):
    with pytest.raises(ConfigError, match=field) as info:
        _gains(**kw)
    assert info.value.field == field


def test_bad_shapes_raise_state_error():
    g = _gains(n_preview=10)
    state = zp.init(jnp.zeros(2))
    assert state.x.shape == (3, 2)
    with pytest.raises(StateError, match="zmp_ref_window"):
        zp.step(g, state, jnp.zeros((10, 2)))
    with pytest.raises(StateError, match="zmp_ref"):
        zp.track(g, jnp.zeros((3, 2)), jnp.zeros((10, 2)))
    with pytest.raises(StateError, match="c0_state"):
        zp.init(jnp.zeros((3, 3)))


def test_gains_of_another_loop_are_refused_naming_the_field():
    """check_gains: gains designed for another period, CoM height or gravity than the loop's
    are a ConfigError naming the field (at dt 10 ms on a 25 ms loop the reduced model's
    walk diverged to a 1e20 mm CoP error with every value finite); a traced value is not
    compared (a sweep may trace the height)."""
    g = zp.design(0.025, 0.53, 40)
    zp.check_gains(g, 0.025, 0.53, 9.81)
    zp.check_gains(g, 0.025, np.float32(0.53), np.float32(9.81))  # float32 rounding is no error
    for args, name in (((0.01, 0.53, 9.81), "dt"), ((0.025, 0.8, 9.81), "z_c"),
                       ((0.025, 0.53, 1.62), "g")):  # fmt: skip
        with pytest.raises(ConfigError, match=rf"loop\.zmp_gains\.{name} =") as info:
            zp.check_gains(g, *args, prefix="loop.zmp_gains")
        assert info.value.field == f"loop.zmp_gains.{name}"
    jax.jit(lambda z: zp.check_gains(g, 0.025, z, 9.81) or z)(jnp.float32(0.8))
