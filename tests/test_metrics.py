"""The figures of merit (jaxdmpc.metrics) on signals with known answers: where the critical
windows lie, when a fall voids them, and the distance to the support polygon."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from known_problems import synthetic_rollout
from scipy.spatial import ConvexHull

from jaxdmpc import gait
from jaxdmpc.gait import DOUBLE, LEFT, RIGHT, WalkPlan
from jaxdmpc.metrics import (
    CRITICAL_WINDOW,
    FRICTION_SATURATED,
    LOADED_FORCE,
    SOLE_HALF,
    closed_loop_metrics,
    rollout_metrics,
    support_distance,
)

DT = 0.002
T = 1000  # 2.0 s
PUSH = 0.4  # s: the window is steps [200, 500)
K0, K1 = round(PUSH / DT), round((PUSH + CRITICAL_WINDOW) / DT)
# onsets whose window's end and k * DT differ by an ulp: 550 * 0.002 = 1.1, but 1.1 + 0.6 =
# 1.7000000000000002 > 850 * 0.002 = 1.7 (compared exactly, the window covered [550, 851), one
# sample too many; the same at 0.81 s)
PUSHES = (PUSH, 1.1, 0.81)


def _error_profile(push=PUSH):
    """CoP error along x (m) and nu, each sample of the window distinct, and the samples just
    outside it larger than any inside: a window shifted or widened by one step changes the
    RMS, the max and the critical nu."""
    K0, K1 = round(push / DT), round((push + CRITICAL_WINDOW) / DT)
    e = np.full(T, 0.001)
    e[K0:K1] = 0.010 + 1e-5 * np.arange(K1 - K0)
    e[K0 - 1] = e[K1] = 0.05
    nu = np.full(T, 0.2)
    nu[K0:K1] = 0.3
    nu[K0 - 1] = nu[K1] = 0.45
    inside = e[K0:K1]
    return e, nu, float(np.sqrt(np.mean(inside**2))), float(inside.max())


def _steps(ref, e, nu, **kw):
    cop = ref.zmp + np.stack([e, np.zeros(T)], axis=-1)
    return synthetic_rollout(T, ref, cop=cop, nu=nu, **kw)


@pytest.mark.parametrize("push", PUSHES)
def test_critical_window_is_the_push_onset_plus_the_window_in_mjx_metrics(push):
    ref = gait.sample(WalkPlan(), np.arange(T) * DT)
    e, nu, rms, mx = _error_profile(push)
    m = closed_loop_metrics(_steps(ref, e, nu), ref.zmp, ref, DT, [push], 0.5)
    # rel 1e-9: float64 sums of 300 samples; a one-step shift moves the RMS by > 1e-3 relative
    assert m["cop_rms_critical"] == pytest.approx(rms, rel=1e-9)
    assert m["cop_max_critical"] == pytest.approx(mx, rel=1e-9)
    assert m["nu_max_critical"] == pytest.approx(0.3)
    assert m["nu_max"] == pytest.approx(0.45)  # the whole walk sees the samples outside


@pytest.mark.parametrize("push", PUSHES)
def test_critical_window_is_the_push_onset_plus_the_window_in_reduced_metrics(push):
    ref = gait.sample(WalkPlan(), np.arange(T) * DT)
    e, nu, rms, mx = _error_profile(push)
    rec = SimpleNamespace(
        cop=ref.zmp + np.stack([e, np.zeros(T)], axis=-1),
        zmp_ref=ref.zmp,
        nu=nu,
        z=np.full((T, 3), 0.5),
        flags=np.ones((T, 5), bool) * np.array([1, 0, 0, 0, 0], bool),
        iterations=np.full(T, 7),
        normal=np.full(T, 324.0),
    )
    # three steps whose DMPC did not converge, one of them without an iteration (no solve:
    # not counted), and one non-finite solve
    rec.flags[[5, 6, 7], 0] = False
    rec.iterations[7] = 0
    rec.flags[9, 2] = True
    m = rollout_metrics(rec, ref, DT, [push], mu_true=0.35)
    assert m["cop_rms_critical"] == pytest.approx(rms, rel=1e-9)
    assert m["cop_max_critical"] == pytest.approx(mx, rel=1e-9)
    assert m["nu_max_critical"] == pytest.approx(0.3)
    # the reduced model's slip: nu above the true friction, here the two samples at 0.45
    assert m["slip_time"] == pytest.approx(2 * DT)
    assert m["solver_not_converged_steps"] == 2 and m["solver_iterations_max"] == 7
    assert m["solver_nonfinite_steps"] == 1
    assert m["contact_lost_steps"] == 0
    rec.normal[[3, 4]] = [0.0, -5.0]  # lost: the floor (1e-6 N) itself and a pull
    rec.normal[5] = 2e-6  # above the floor: a contact, however light
    assert rollout_metrics(rec, ref, DT, [push], mu_true=0.35)["contact_lost_steps"] == 2
    unpushed = rollout_metrics(rec, ref, DT, [], mu_true=0.35)
    assert unpushed["cop_rms_critical"] is None and unpushed["nu_max_critical"] is None


@pytest.mark.parametrize("push", PUSHES)
@pytest.mark.parametrize(
    ("after_end", "measured"), [(-250, False), (-1, False), (0, True), (100, True), (-400, False)]
)
def test_a_fall_before_the_end_of_a_critical_window_voids_it(push, after_end, measured):
    """A window cut short by the fall is not measured (its few samples before the fall would
    be compared with other walks' whole windows); one that ended before the fall is, at
    every onset of PUSHES: the cut is judged with in_window's slack (compared exactly, the
    window of 1.1 s ended at 1.7000000000000002 s > 850 * 0.002 and a fall at step 850,
    the first after the window, voided it). ``after_end``: the fall's step after the
    window's last + 1 (-400: before the push)."""
    ref = gait.sample(WalkPlan(), np.arange(T) * DT)
    e, nu, rms, _ = _error_profile(push)
    fall_step = round((push + CRITICAL_WINDOW) / DT) + after_end
    roll = _steps(ref, e, nu, fallen=np.arange(T) >= fall_step)
    m = closed_loop_metrics(roll, ref.zmp, ref, DT, [push], 0.5)
    assert m["fallen"] and m["survival_time"] == pytest.approx(fall_step * DT)
    if measured:
        assert m["cop_rms_critical"] == pytest.approx(rms, rel=1e-9)
    else:
        assert m["cop_rms_critical"] is None and m["nu_max_critical"] is None
        assert m["cop_max_critical"] is None
    # a window running past the end of a rollout that stood is measured over what there is
    short = closed_loop_metrics(_steps(ref, e, nu), ref.zmp, ref, DT, [1.8], 0.5)
    assert short["cop_rms_critical"] == pytest.approx(0.001)


def _hull_distance(pts, p):
    """Distance of p to the convex hull of pts (scipy's hull, then the nearest edge)."""
    hull = ConvexHull(pts)
    if np.max(hull.equations[:, :2] @ p + hull.equations[:, 2]) <= 0:
        return 0.0
    best = np.inf
    for i, j in hull.simplices:
        a, ab = pts[i], pts[j] - pts[i]
        u = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(p - a - u * ab)))
    return best


def test_support_distance_is_the_distance_to_the_soles_convex_hull():
    """Against scipy's convex hull of the soles' corners, on points around every phase of the
    default walk; in double support the bounding box's open corners are outside."""
    plan = WalkPlan()
    t = np.arange(int(plan.duration / DT)) * DT
    ref = gait.sample(plan, t)
    h = np.asarray(SOLE_HALF)
    signs = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
    rng = np.random.default_rng(3)
    ks = np.concatenate([np.flatnonzero(ref.phase == ph)[::97] for ph in (DOUBLE, LEFT, RIGHT)])
    assert len(ks) > 30
    p = 0.5 * (ref.left[ks] + ref.right[ks]) + rng.uniform(-0.2, 0.2, (len(ks), 2))
    got = support_distance(ref, ks, p)
    for i, k in enumerate(ks):
        feet = {LEFT: [ref.left[k]], RIGHT: [ref.right[k]]}.get(
            int(ref.phase[k]), [ref.left[k], ref.right[k]]
        )
        pts = np.concatenate([f + signs * h for f in feet])
        # 1e-9 m: float64 rounding of the closed form and of the reference's edge projections
        assert got[i] == pytest.approx(_hull_distance(pts, p[i]), abs=1e-9), (k, p[i])
    assert np.sum(got == 0) > 3 and np.sum(got > 0) > 10  # both sides of the boundary seen
    # a diagonal double support: the bounding box's open corner lies outside the hull
    ds = np.flatnonzero((ref.phase == DOUBLE) & (np.abs(ref.left[:, 0] - ref.right[:, 0]) > 0.05))
    k = ds[len(ds) // 2 : len(ds) // 2 + 1]
    lo = np.minimum(ref.left[k], ref.right[k]) - h
    hi = np.maximum(ref.left[k], ref.right[k]) + h
    corners = np.array([[x, y] for x in (lo[0, 0], hi[0, 0]) for y in (lo[0, 1], hi[0, 1])])
    d = support_distance(ref, np.repeat(k, 4), corners)
    assert np.sum(d < 1e-12) == 2 and d.max() > 0.02  # two corners on the hull, two open


def test_slip_is_the_loaded_saturated_soles_travel_after_the_settle():
    """foot_travel: a loaded sole's horizontal path; foot_slip: the part of it with friction
    saturated; slip_time: the time any loaded sole slides; none of it in the first 0.1 s,
    and an unloaded (swinging) sole's motion is not the contact's."""
    ref = gait.sample(WalkPlan(), np.arange(T) * DT)
    force = np.zeros((T, 2, 3))
    force[..., 2] = 50.0
    force[:, 1, 2] = 0.5 * LOADED_FORCE  # the right sole swings all along
    vel = np.zeros((T, 2, 3))
    vel[:, :, :2] = (0.06, 0.08)  # 0.1 m/s along the floor, both soles
    vel[:, :, 2] = 1.0  # vertical speed is not travel along the floor
    use = np.full((T, 2), 0.5)
    use[10:30, 0] = 1.0  # saturated within the settle (0.02-0.06 s): not counted
    use[300:320, 0] = 1.0  # 20 steps, 40 ms, of sliding
    use[400:410, :] = 1.0  # 10 steps with both saturated: only the loaded left one slides
    roll = synthetic_rollout(T, ref, foot_force=force, foot_vel=vel, friction_use=use)
    m = closed_loop_metrics(roll, ref.zmp, ref, DT, [], 0.5)
    settled = T - round(0.1 / DT)
    # rel 1e-9: float64 sums of at most 950 equal terms
    assert m["foot_travel_left"] == pytest.approx(0.1 * settled * DT, rel=1e-9)
    assert m["foot_slip_left"] == pytest.approx(0.1 * 30 * DT, rel=1e-9)
    assert m["foot_travel_right"] == 0.0 and m["foot_slip_right"] == 0.0
    assert m["slip_time"] == pytest.approx(30 * DT, rel=1e-9)
    # a use just below FRICTION_SATURATED is a sticking contact
    use[300:320, 0] = FRICTION_SATURATED - 1e-4
    m = closed_loop_metrics(
        synthetic_rollout(T, ref, foot_force=force, foot_vel=vel, friction_use=use),
        ref.zmp, ref, DT, [], 0.5,
    )  # fmt: skip
    assert m["foot_slip_left"] == pytest.approx(0.1 * 10 * DT, rel=1e-9)
