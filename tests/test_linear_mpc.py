"""Unconstrained linear MPC (Wieber 2006) against its closed form, built from the definition.

The reference is numpy float64 and written from the paper, not from the library's helpers:
Wieber's explicit condensed maps of the jerk-driven cart-table (steps i = 1..N, jerk j),

    Z = P_zs x_k + P_zu U,  P_zs[i] = [1, i dt, i^2 dt^2 / 2 - z_c / g],
    P_zu[i, j] = (1 + 3 (i - j) + 3 (i - j)^2) dt^3 / 6 - dt z_c / g   (j < i, 1-based i),

and the minimiser of (1/2) sum ||Z_i - Z^ref_i||^2 + (r/2) sum ||u_i||^2 (the module's cost,
one relative weight r on the jerk), U* = -(P_zu' P_zu + r I)^-1 P_zu' (P_zs x_k - Z^ref). The
receding-horizon reference uses the hand-written triple integrator (A, B) and p = c - z_c c''/g.

Comparisons with the float64 reference run under ``jax.enable_x64(True)`` (per test): the
module's Hessian has condition ~4e3 at the DMPC defaults, so float32 rounding (~2e-4 relative
in U) would hide the errors the tight checks look for. One test runs in float32, the dtype of
the closed loop and of the DMPC's first guess, with its own tolerance.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdmpc.baselines import linear_mpc as lm
from jaxdmpc.linalg import JITTER

DT = 0.025  # s, the DMPC's preview period (configs/default.toml)
N = 40  # steps, the DMPC's preview length
Z_C = 0.53  # m, iCub CoM height
G = 9.81  # m/s^2
R = 1e-6  # s^6, = omega_u / (omega_b g^2) at the defaults (9.62e-5 / 9.81^2)

MAP_TOL = 1e-12
"""Relative: zmp_maps against Wieber's explicit entries; the module multiplies powers of A
in float64, so only a few ulps apart (measured 1.4e-15 at N = 160)."""
EXACT_TOL = 2e-4
"""Relative (to max |U|) gap to the exact minimiser in float64. spd_solve adds a Tikhonov
jitter JITTER * mean diag(H) to H = P' P + r I, which moves U by at most
JITTER * mean diag(H) / lambda_min(H) relative: 1.0e-5 at the defaults and 7.3e-5 at
dt = 0.01, N = 160 (each test asserts its bound is below this). Measured 7.9e-6 and 2.4e-5.
An error in the model (sign of z_c/g, dt by 1 %, step indexing) moves U[0] by >= 1.8e-2
(measured: +z_c/g 0.71, no z_c/g 0.69, dt * 1.01 1.8e-2, steps 0..N-1 6.7e-2)."""
JITTERED_TOL = 1e-9
"""Relative gap to the minimiser with that same jitter in the reference: then only float64
rounding amplified by cond(H) <= 1.1e5 remains (measured 2.5e-13, 5.3e-12 at N = 160)."""
ZMP_EXACT_TOL = 5e-6
"""m: previewed ZMP against the exact one in float64, moved only by U's jitter error
(measured 1.5e-7 m at the defaults, 8.0e-7 m at dt = 0.01, N = 160)."""
F32_TOL = 1e-3
"""Relative (to max |U|) in float32 at the defaults: cond(H) ~3.7e3 times float32's 6e-8
is 2.2e-4 (measured 1.1e-4)."""
F32_ZMP_TOL = 1e-4
"""m: the float32 previewed ZMP at the defaults (measured 1.2e-5 m)."""
ROLL_TOL = 1e-9
"""Relative (to each quantity's max) between the jitted receding-horizon steps and the numpy
loop with the jittered reference: float64 rounding over 30 steps only (measured 1.5e-13)."""

C0 = np.array([[0.01, -0.02], [0.1, 0.05], [0.5, -0.3]])
"""A moving start (m, m/s, m/s^2 per axis): the z_c/g and dt terms of P_zs all act."""


def _wieber_maps(dt, n, z_c, g, sign=-1.0, first=1):
    """Wieber 2006's P_zs (n, 3) and P_zu (n, n); ``sign``/``first`` only to build wrong models."""
    i = np.arange(first, n + first, dtype=float)[:, None]
    Pzs = np.hstack([np.ones_like(i), i * dt, i * i * dt * dt / 2 + sign * z_c / g])
    k = np.subtract.outer(np.arange(n), np.arange(n)).astype(float)  # (i - j), 0-based
    Pzu = np.where(k >= 0, (1 + 3 * k + 3 * k * k) * dt**3 / 6 + sign * dt * z_c / g, 0.0)
    return Pzs, Pzu


def _reference(dt, c0, zmp_ref, z_c, r, g=G, jitter=0.0, **model):
    """(U, Z) of the closed form; ``jitter`` adds spd_solve's Tikhonov term to H."""
    n = zmp_ref.shape[0]
    Pzs, Pzu = _wieber_maps(dt, n, z_c, g, **model)
    H = Pzu.T @ Pzu + r * np.eye(n)
    H = H + jitter * np.trace(H) / n * np.eye(n)
    U = np.linalg.solve(H, -Pzu.T @ (Pzs @ c0 - zmp_ref))
    # The ZMP of the definition: the shared P_zu is what the cost saw; P_zs for the free part.
    return U, Pzs @ c0 + Pzu @ U


def _jitter_bound(dt, n, z_c, r, g=G):
    _, Pzu = _wieber_maps(dt, n, z_c, g)
    H = Pzu.T @ Pzu + r * np.eye(n)
    return JITTER * np.trace(H) / n / np.linalg.eigvalsh(H).min()


def _zmp_ref(n, seed=0):
    """A smooth-ish ZMP reference around 2 cm (a random walk of 1 mm steps), m."""
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(size=(n, 2)) * 1e-3, axis=0) + 0.02


def _integrator(dt):
    """Exact constant-jerk discretisation of the triple integrator, written out."""
    A = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    B = np.array([dt**3 / 6, dt * dt / 2, dt])
    return A, B


def test_wieber_maps_are_the_cart_table_recurrence():
    """The reference's explicit maps equal a loop of x+ = A x + B u, p = c - (z_c/g) c''.

    Guards the reference itself: the closed-form entries are checked against the recurrence
    the model is defined by, so the tests below compare the module with the model.
    """
    rng = np.random.default_rng(3)
    U = rng.normal(size=(N, 2)) * 10
    A, B = _integrator(DT)
    x, Z = C0.copy(), []
    for u in U:
        x = A @ x + np.outer(B, u)
        Z.append(x[0] - Z_C / G * x[2])
    Pzs, Pzu = _wieber_maps(DT, N, Z_C, G)
    np.testing.assert_allclose(Pzs @ C0 + Pzu @ U, np.array(Z), rtol=0, atol=1e-13)


@pytest.mark.parametrize("dt, n, z_c", [(DT, N, Z_C), (0.01, 160, 0.814)])
def test_zmp_maps_match_wieber(dt, n, z_c):
    """``zmp_maps`` (P_x, P) against Wieber's P_zs, P_zu entry by entry (float64)."""
    with jax.enable_x64(True):
        Px, P = lm.zmp_maps(dt, n, z_c, G, jnp.float64)
        Pzs, Pzu = _wieber_maps(dt, n, z_c, G)
        np.testing.assert_allclose(np.asarray(Px), Pzs, rtol=MAP_TOL, atol=0)
        np.testing.assert_allclose(np.asarray(P), Pzu, rtol=0, atol=MAP_TOL * np.abs(Pzu).max())
        assert np.all(np.asarray(P)[np.triu_indices(n, 1)] == 0.0)  # causal


@pytest.mark.parametrize(
    "dt, n, z_c, r", [(DT, N, Z_C, R), (0.01, 160, 0.53, 1e-6), (DT, N, 0.814, 1e-4)]
)
def test_solve_matches_closed_form(dt, n, z_c, r):
    """``solve`` against U* and Z of the definition, in float64, from a moving start.

    Checked twice: against the exact minimiser within the jitter bound (EXACT_TOL), and
    against the minimiser of the jittered Hessian tightly (JITTERED_TOL), so that the only
    gap to the definition is spd_solve's documented regularisation.
    """
    assert _jitter_bound(dt, n, z_c, r) < EXACT_TOL
    zref = _zmp_ref(n)
    U, Z = _reference(dt, C0, zref, z_c, r)
    Uj, Zj = _reference(dt, C0, zref, z_c, r, jitter=JITTER)
    with jax.enable_x64(True):
        sol = lm.solve(dt, jnp.asarray(C0), jnp.asarray(zref), z_c, r, G)
        assert sol.U.dtype == jnp.float64 and sol.U.shape == (n, 2)
        got_u, got_z = np.asarray(sol.U), np.asarray(sol.zmp)
    scale = np.abs(U).max()
    assert np.abs(got_u - U).max() < EXACT_TOL * scale
    assert np.abs(got_z - Z).max() < ZMP_EXACT_TOL
    assert np.abs(got_u - Uj).max() < JITTERED_TOL * scale
    assert np.abs(got_z - Zj).max() < JITTERED_TOL


def test_first_jerk_detects_a_wrong_model():
    """U[0] (what the closed loop applies) against the reference, and against wrong models.

    Each wrong model (+z_c/g, no z_c/g term, dt off by 1 %, the cost on steps 0..N-1 instead
    of 1..N) moves U[0] by more than 50 EXACT_TOL from a moving start, so a module with that
    error fails the first assertion; the second assertion keeps the check from being vacuous.
    """
    zref = _zmp_ref(N)
    U, _ = _reference(DT, C0, zref, Z_C, R)
    with jax.enable_x64(True):
        u0 = np.asarray(lm.solve(DT, jnp.asarray(C0), jnp.asarray(zref), Z_C, R, G).U[0])
    scale = np.abs(U[0]).max()
    assert np.abs(u0 - U[0]).max() < EXACT_TOL * scale
    wrong = {
        "+z_c/g": _reference(DT, C0, zref, Z_C, R, sign=1.0)[0],
        "no z_c/g": _reference(DT, C0, zref, Z_C, R, sign=0.0)[0],
        "dt * 1.01": _reference(1.01 * DT, C0, zref, Z_C, R)[0],
        "steps 0..N-1": _reference(DT, C0, zref, Z_C, R, first=0)[0],
    }
    for name, Uw in wrong.items():
        assert np.abs(Uw[0] - U[0]).max() > 50 * EXACT_TOL * scale, name
        assert np.abs(u0 - Uw[0]).max() > 50 * EXACT_TOL * scale, name


def test_solve_float32_and_traced_height():
    """Default float32, as the DMPC's first guess calls it: z_c and r traced under jit."""
    zref = _zmp_ref(N, seed=1)
    U, Z = _reference(DT, C0, zref, Z_C, R)
    fn = jax.jit(lm.solve, static_argnums=0)
    sol = fn(DT, jnp.asarray(C0, jnp.float32), jnp.asarray(zref, jnp.float32), Z_C, R, G)
    assert sol.U.dtype == jnp.float32 and sol.zmp.dtype == jnp.float32
    assert np.abs(np.asarray(sol.U) - U).max() < F32_TOL * np.abs(U).max()
    assert np.abs(np.asarray(sol.zmp) - Z).max() < F32_ZMP_TOL
    # A traced height is the same program: a second height reuses it and moves U.
    U2, _ = _reference(DT, C0, zref, 0.6, R)
    sol2 = fn(DT, jnp.asarray(C0, jnp.float32), jnp.asarray(zref, jnp.float32), 0.6, R, G)
    assert np.abs(np.asarray(sol2.U) - U2).max() < F32_TOL * np.abs(U2).max()


def test_receding_horizon_steps_match_numpy_loop():
    """30 jitted ``step`` calls (solve, apply U[0]) against a numpy loop of the definition.

    The loop uses the hand-written (A, B), p = c - (z_c/g) c'' of the new state (what
    ``step`` returns), and the jittered closed form (the exact one is checked above), so the
    comparison is tight. The reference window slides over a 0.1 m ZMP step in x.
    """
    n_t = 30
    ref = np.zeros((n_t + N, 2))
    ref[10:, 0] = 0.1
    ref[:, 1] = 0.02
    A, B = _integrator(DT)
    x, xs, us, zs = C0.copy(), [], [], []
    for k in range(n_t):
        U, _ = _reference(DT, x, ref[k + 1 : k + 1 + N], Z_C, R, jitter=JITTER)
        x = A @ x + np.outer(B, U[0])
        xs.append(x.copy())
        us.append(U[0])
        zs.append(x[0] - Z_C / G * x[2])
    with jax.enable_x64(True):
        step = jax.jit(lm.step, static_argnums=0)
        state, got = lm.LinearMPCState(jnp.asarray(C0)), []
        for k in range(n_t):
            state, u, zmp = step(DT, state, jnp.asarray(ref[k + 1 : k + 1 + N]), Z_C, R, G)
            got.append((np.asarray(state.x), np.asarray(u), np.asarray(zmp)))
    for i, want in enumerate((np.array(xs), np.array(us), np.array(zs))):
        have = np.array([g[i] for g in got])
        assert have.shape == want.shape
        np.testing.assert_allclose(have, want, rtol=0, atol=ROLL_TOL * np.abs(want).max())
    # The controller does move the ZMP toward the new reference (not a vacuous loop).
    assert zs[-1][0] > 0.05


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"c0": np.zeros((2, 3), np.float32)}, "linear_mpc.c0"),
        ({"zmp_ref": np.zeros((N, 3), np.float32)}, "linear_mpc.zmp_ref"),
        ({"zmp_ref": np.zeros((0, 2), np.float32)}, "linear_mpc.zmp_ref"),
        ({"r": -1.0}, "linear_mpc.r"),
        ({"r": float("nan")}, "linear_mpc.r"),
        ({"z_c": 0.0}, "linear_mpc.z_c"),
        ({"g": 0.0}, "linear_mpc.g"),
        # real numbers only: a numeric string or a bool would convert to one, a complex not
        ({"z_c": "0.8"}, "linear_mpc.z_c"),
        ({"z_c": True}, "linear_mpc.z_c"),
        ({"g": 9.81 + 1j}, "linear_mpc.g"),
        ({"r": None}, "linear_mpc.r"),
    ],
)
def test_bad_input_names_the_field(kw, field):
    """A bad shape, or a concrete value out of range, is a StateError naming the field (before
    the check a negative r gave NaN jerks without a word); r = 0 (no jerk weight) is valid."""
    from jaxdmpc.errors import StateError

    z = np.zeros
    args = {"c0": z((3, 2), np.float32), "zmp_ref": z((N, 2), np.float32), "z_c": Z_C, "r": R,
            "g": G}  # fmt: skip
    with pytest.raises(StateError, match=field.replace(".", r"\.")):
        lm.solve(DT, **(args | kw))
    assert np.isfinite(np.asarray(lm.solve(DT, **(args | {"r": 0.0})).U)).all()


def test_bad_period_and_an_integer_reference():
    """dt <= 0 or NaN is a ConfigError naming linear_mpc.dt (0 gave zero jerks, NaN NaN
    jerks, without a word); an integer reference is designed in float32 (an int32 one cast
    z_c and the maps to integers: NaN jerks), a list like an array."""
    from jaxdmpc.errors import ConfigError

    c0 = np.array([[0.0, 0.0], [0.1, 0.05], [0.0, 0.0]], np.float32)
    for dt in (0.0, -DT, float("nan")):
        with pytest.raises(ConfigError, match=r"linear_mpc\.dt =") as info:
            lm.solve(dt, c0, np.zeros((N, 2), np.float32), Z_C, R, G)
        assert info.value.field == "linear_mpc.dt"
    ref = np.zeros((N, 2), np.int32)
    ref[N // 2 :, 1] = 1  # a step of 1 m: integers
    want = lm.solve(DT, c0, ref.astype(np.float32), Z_C, R, G).U
    got = lm.solve(DT, c0, jnp.asarray(ref), Z_C, R, G).U
    assert got.dtype == jnp.float32 and np.isfinite(np.asarray(got)).all()
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    np.testing.assert_array_equal(np.asarray(lm.solve(DT, c0, ref.tolist(), Z_C, R, G).U), want)
