"""Footstep plan, ZMP reference (G2) and swing-foot curve (G3) of jaxdmpc.gait."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdmpc import gait
from jaxdmpc.errors import ConfigError

DT = 0.01  # s
SLOPE_RTOL = 1e-9
"""Relative slack on the derived per-sample ZMP jump bound: the reference is exactly
piecewise linear, so only rounding of k * dt separates it from the bound."""
FLAT_TOL = 1e-12
"""m: the swing height 1e-9 s before touch-down is 64 h (1.6e-9)^3, ~1e-26 m; and the
floating point of the quintic at phi = 1."""

PLANS = [
    gait.WalkPlan(),
    gait.WalkPlan(initial_double_support=0.1),  # shorter than one double support
    gait.WalkPlan(double_support_ratio=0.5, step_period=0.6, n_steps=3),
    gait.WalkPlan(n_steps=1),
    gait.WalkPlan(step_length=0.0, n_steps=4),
]


def _runs(a: np.ndarray) -> tuple[list[int], list[int]]:
    edges = np.flatnonzero(np.diff(a)) + 1
    starts = np.concatenate([[0], edges])
    lengths = np.diff(np.concatenate([starts, [a.size]]))
    return a[starts].tolist(), lengths.tolist()


def _previous_row(i: int) -> int:
    """Row of footsteps() where the swing foot of step i stood before it (rows 0/1: initial)."""
    return {1: 1, 2: 0}.get(i, i - 1)


def _final_mid(plan: gait.WalkPlan) -> np.ndarray:
    f = gait.footsteps(plan)
    n = plan.n_steps
    if n == 0:
        return 0.5 * (f[0] + f[1])
    return 0.5 * (f[1 + n] + f[_previous_row(n + 1)])  # last placement, and the other foot


def _stance_centres(plan: gait.WalkPlan) -> np.ndarray:
    """s_0 .. s_{n+1} of (G2), from the footsteps alone."""
    f = gait.footsteps(plan)
    n = plan.n_steps
    s = [0.5 * (f[0] + f[1]), f[0]]
    s += [f[1 + i] for i in range(1, n)]
    s.append(_final_mid(plan))
    return np.asarray(s) if n > 0 else np.asarray(s[:1])


def test_footsteps_alternate_and_close():
    plan = gait.WalkPlan()
    f = gait.footsteps(plan)
    half = plan.step_width / 2
    assert f.shape == (plan.n_steps + 2, 2)
    np.testing.assert_array_equal(f[:2], [[0.0, half], [0.0, -half]])
    for i in range(1, plan.n_steps + 1):
        assert f[1 + i, 1] == (-half if i % 2 == 1 else half)  # right foot swings first
        if i >= 2:
            assert np.sign(f[1 + i, 1]) != np.sign(f[i, 1])  # sides alternate
    np.testing.assert_allclose(np.diff(f[1:-1, 0]), plan.step_length)
    assert f[-1, 0] == f[-2, 0]  # the last step closes the feet side by side
    assert gait.footsteps(gait.WalkPlan(n_steps=0)).shape == (2, 2)


@pytest.mark.parametrize("plan", PLANS, ids=range(len(PLANS)))
def test_zmp_reference_is_continuous(plan):
    ref = gait.zmp_reference(plan, DT)
    s = _stance_centres(plan)
    t_ds = plan.double_support
    # Largest slope of (G2): each regular double support, and the initial shift.
    slope = np.linalg.norm(np.diff(s[1:], axis=0), axis=1).max(initial=0.0) / t_ds
    slope = max(slope, np.linalg.norm(s[1] - s[0]) / min(plan.initial_double_support, t_ds))
    bound = slope * DT * (1 + SLOPE_RTOL)
    jumps = np.linalg.norm(np.diff(ref.zmp, axis=0), axis=1)
    assert jumps.max() <= bound
    assert jumps.max() >= 0.99 * bound  # the bound is reached: the check is tight
    # For the default plan this is the brief's ~ step_length * dt / T_ds scale.
    if plan == gait.WalkPlan():
        assert jumps.max() <= np.hypot(plan.step_length, plan.step_width) * DT / t_ds * 1.001


@pytest.mark.parametrize("plan", PLANS, ids=range(len(PLANS)))
def test_zmp_is_stance_foot_centre_in_single_support(plan):
    ref = gait.zmp_reference(plan, DT)
    left, right = ref.phase == gait.LEFT, ref.phase == gait.RIGHT
    assert left.any() and right.any() or plan.n_steps == 1
    np.testing.assert_array_equal(ref.zmp[left], ref.left[left])
    np.testing.assert_array_equal(ref.zmp[right], ref.right[right])
    # The stance foot is the one that does not swing.
    np.testing.assert_array_equal(ref.swing_foot[left], gait.RIGHT)
    np.testing.assert_array_equal(ref.swing_foot[right], gait.LEFT)
    np.testing.assert_array_equal(ref.swing_foot[ref.phase == gait.DOUBLE], gait.DOUBLE)


@pytest.mark.parametrize("plan", PLANS, ids=range(len(PLANS)))
def test_phases_cover_the_duration(plan):
    ref = gait.zmp_reference(plan, DT)
    n_t = int(round(plan.duration / DT)) + 1
    assert ref.t.shape == (n_t,) and ref.zmp.shape == (n_t, 2)
    assert ref.phase.shape == ref.swing_foot.shape == ref.swing_phase.shape == (n_t,)
    assert ref.left.shape == ref.right.shape == (n_t, 2)
    assert ref.phase.dtype.kind == "i" and ref.zmp.dtype == np.float64
    np.testing.assert_allclose(ref.t, np.arange(n_t) * DT)
    assert set(np.unique(ref.phase)) <= {gait.DOUBLE, gait.LEFT, gait.RIGHT}
    codes, lengths = _runs(ref.phase)
    stance = [gait.LEFT if i % 2 == 1 else gait.RIGHT for i in range(1, plan.n_steps + 1)]
    expected = [gait.DOUBLE]
    for c in stance:
        expected += [c, gait.DOUBLE]
    assert codes == expected
    n_ss = plan.single_support / DT
    assert all(abs(n - n_ss) <= 1 for n in lengths[1::2])
    assert abs(sum(lengths[1::2]) - plan.n_steps * n_ss) <= plan.n_steps
    assert np.all((ref.swing_phase >= 0) & (ref.swing_phase <= 1))
    assert np.all(ref.swing_phase[ref.phase == gait.DOUBLE] == 0)
    # Initial and final rests at the feet midpoints.
    f = gait.footsteps(plan)
    np.testing.assert_allclose(ref.zmp[0], 0.5 * (f[0] + f[1]))
    np.testing.assert_allclose(ref.zmp[-1], _final_mid(plan))


def test_duration_extends_by_holding_the_last_value():
    plan = gait.WalkPlan()
    base = gait.zmp_reference(plan, DT)
    longer = gait.zmp_reference(plan, DT, plan.duration + 160 * DT)
    n = base.t.size
    assert longer.t.size == n + 160
    for a, b in zip(base, longer, strict=True):
        np.testing.assert_array_equal(b[:n], a)
    np.testing.assert_array_equal(longer.zmp[n:], np.broadcast_to(base.zmp[-1], (160, 2)))
    assert np.all(longer.phase[n:] == gait.DOUBLE)
    assert gait.zmp_reference(plan, DT, 1.0).t.size == 101  # shorter spans truncate


def test_swing_foot_lifts_and_lands_flat():
    plan, h = gait.WalkPlan(), 0.03
    f = gait.footsteps(plan)
    t_ss = plan.single_support
    for i in range(1, plan.n_steps + 1):
        ti = plan.initial_double_support + (i - 1) * plan.step_period
        before = f[_previous_row(i)]
        pts = np.array([ti, ti + 1e-9, ti + t_ss / 2, ti + t_ss - 1e-9, ti + t_ss])
        p = gait.swing_foot_position(plan, pts, lift_height=h)
        assert p.shape == (5, 3)
        assert p[0, 2] == 0.0 and p[-1, 2] == 0.0  # lift-off, touch-down
        assert p[1, 2] < FLAT_TOL and p[3, 2] < FLAT_TOL  # zero vertical velocity there
        assert p[2, 2] == pytest.approx(h, rel=1e-12)  # apex at mid-swing
        np.testing.assert_allclose(p[0, :2], before, atol=FLAT_TOL)
        np.testing.assert_allclose(p[-1, :2], f[1 + i], atol=FLAT_TOL)
    t = np.arange(0, plan.duration, 1e-3)
    p = gait.swing_foot_position(plan, t, lift_height=h)
    assert p[:, 2].min() == 0.0 and p[:, 2].max() <= h * (1 + 1e-12)
    assert p[:, 2].max() >= h * (1 - 1e-4)
    ref_phase = gait.zmp_reference(plan, 1e-3).phase[: t.size]
    assert np.all(p[ref_phase == gait.DOUBLE, 2] == 0.0)
    # Continuous through each swing: per-millisecond moves stay below the quintic's peak
    # speed 1.875 d / T_ss, d <= 2 L the distance the foot travels (one foot passes the other).
    same = ref_phase[1:] == ref_phase[:-1]  # lift-off switches to the other foot
    step = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)[same & (ref_phase[1:] != 0)]
    assert step.max() <= 1.875 * 2 * plan.step_length / t_ss * 1e-3 * (1 + 1e-6)
    assert step.max() >= 0.99 * 1.875 * 2 * plan.step_length / t_ss * 1e-3


@pytest.mark.parametrize(
    "field, value",
    [
        ("step_length", float("nan")),
        ("step_width", 0.0),
        ("step_width", -0.1),
        ("step_period", 0.0),
        ("step_period", float("inf")),
        ("double_support_ratio", 1.0),
        ("double_support_ratio", -0.1),
        ("n_steps", -1),
        ("n_steps", 2.5),
        ("n_steps", True),
        ("initial_double_support", -1.0),
        ("final_double_support", float("nan")),
    ],
)
def test_bad_walk_plan_raises_config_error(field, value):
    with pytest.raises(ConfigError, match=f"walk.{field}") as info:
        dataclasses.replace(gait.WalkPlan(), **{field: value})
    assert info.value.field == f"walk.{field}" and info.value.value is value


def test_bad_sampling_raises_config_error():
    with pytest.raises(ConfigError, match="gait.dt"):
        gait.zmp_reference(gait.WalkPlan(), 0.0)
    with pytest.raises(ConfigError, match="gait.duration"):
        gait.zmp_reference(gait.WalkPlan(), DT, -1.0)
    with pytest.raises(ConfigError, match="gait.lift_height"):
        gait.swing_foot_position(gait.WalkPlan(), [0.0], lift_height=-0.01)
    # a non-finite sample time: the error names its index and value
    with pytest.raises(ConfigError, match=r"gait.t\[2\] = nan") as info:
        gait.sample(gait.WalkPlan(), [0.0, 0.01, np.nan, 0.03])
    assert info.value.field == "gait.t[2]"
    with pytest.raises(ConfigError, match=r"gait.t = 'shape \(2, 2\)'"):
        gait.sample(gait.WalkPlan(), np.zeros((2, 2)))


def test_preview_window_clamps_and_jits():
    ref = np.arange(20, dtype=np.float32).reshape(10, 2)
    n = 4
    window = jax.jit(gait.preview_window, static_argnames=("n", "include_current"))
    for k in [0, 3, 7, 9, 12]:
        rows = np.minimum(np.arange(k + 1, k + 1 + n), 9)
        got = window(jnp.asarray(ref), k, n=n)
        assert got.shape == (n, 2) and got.dtype == jnp.float32
        np.testing.assert_array_equal(got, ref[rows])
        cur = window(jnp.asarray(ref), k, n=n, include_current=True)
        np.testing.assert_array_equal(cur, ref[np.minimum(np.arange(k, k + 1 + n), 9)])
    # Traced index inside a scan, as the planners use it.
    _, rows = jax.lax.scan(
        lambda c, k: (c, gait.preview_window(jnp.asarray(ref), k, 2)), 0, jnp.arange(10)
    )
    assert rows.shape == (10, 2, 2)
    np.testing.assert_array_equal(rows[-1], ref[[9, 9]])
    for n in (0, 2.7, True, "4"):  # 2.7 was truncated to a window of 2
        with pytest.raises(ConfigError, match="preview_window.n"):
            gait.preview_window(jnp.asarray(ref), 0, n)


@pytest.mark.parametrize("dt", [0.002, 0.01, 0.025])
def test_in_window_takes_the_samples_of_the_decimal_interval(dt):
    """A window [start, start + duration) of sample times k * dt covers exactly the samples
    round(start / dt) <= k < round((start + duration) / dt), though the floating-point ends
    and k * dt differ by an ulp at many onsets (e.g. 1.1 + 0.6 > 850 * 0.002 = 1.7)."""
    t = np.arange(round(4.0 / dt)) * dt
    for k0 in range(0, round(3.0 / dt)):
        start = round(k0 * dt, 6)  # the onset as a config spells it
        for duration in (0.1, 0.6):
            got = np.flatnonzero(gait.in_window(t, start, duration))
            want = np.arange(k0, k0 + round(duration / dt))
            np.testing.assert_array_equal(got, want, err_msg=f"start {start}, {duration} s")


def test_push_profile_sums_the_pushes_over_their_samples():
    Push = dataclasses.make_dataclass("Push", ["t", "duration", "force"])
    pushes = [Push(0.2, 0.1, (0.0, 30.0, 0.0)), Push(0.25, 0.1, (10.0, 0.0, 0.0))]
    F = gait.push_profile(np.arange(60) * DT, pushes, 2.0)
    assert F.shape == (60, 3)
    # 0.2 + 0.1 = 0.30000000000000004 > 30 * 0.01: an exact comparison gave the push 11 rows
    np.testing.assert_array_equal(np.flatnonzero(F[:, 1]), np.arange(20, 30))
    np.testing.assert_array_equal(np.flatnonzero(F[:, 0]), np.arange(25, 35))
    assert np.all(F[20:30, 1] == 60.0) and np.all(F[25:35, 0] == 20.0)
