r"""Figures of merit of a rollout (the paper's section V.B), computed with numpy on the host.

* CoP tracking: RMS of ||p - p^r|| over the run, and the max and RMS inside the critical
  windows [t_push, t_push + CRITICAL_WINDOW] after each push onset (Fig. 10-11); None (not
  measured, NaN in a sweep's table) for a walk without a critical window (unpushed) and, in
  MJX, for a walk that fell or stopped before the end of one of its windows (the samples
  before a fall are not comparable with another walk's whole window; the fall is its own
  figure). A window past the end of the rollout is measured over what the rollout has.
* Required friction nu = F_t / F_n (Fig. 12): max and its time series. Slips: in the reduced
  simulation (:func:`rollout_metrics`, where nu is the contact force the model's motion
  demands) ``slip_time`` is the time with nu above the true floor friction mu. In MJX
  (:func:`closed_loop_metrics`) the measured nu is the friction the contact uses, which the
  friction cone bounds by mu, so nu > mu never happens there; a slip is read from the
  contact's friction pyramid (:mod:`jaxdmpc.sim.measure`, "friction use"): ``slip_time`` is
  the time with a loaded sole's contact forces on the surface of their pyramids (use >=
  FRICTION_SATURATED) and ``foot_slip_*`` the distance each sole travels while so.
  ``foot_travel_*`` is the distance a sole travels while loaded at all, which adds the creep
  of MuJoCo's soft contacts. A sticking contact near its limit saturates now and then (a
  box at 90 % of its friction limit on 1-2 % of the steps, in stick-slip), so slip_time is
  not 0 for a walk that holds (touch-down and lift-off: 30-90 ms over a six-step walk); the
  distance is the figure that says a sole slid. The use is a sole's total, weighted by the
  normal force: a sole pivoting on one loaded corner while its light corners slide reads
  below saturation (a turn on the spot is not counted as a slip).
* CoM height range (Fig. 13).
* CoP outside the support: the distance of the CoP to the planned support (sole rectangles of
  half-size SOLE_HALF around each stance foot of the gait; in double support their convex
  hull, :func:`support_distance`), max and time spent outside. In the reduced simulation
  the CoP is the model's ZMP and this is the tip-over demand. In MJX the measured CoP lies
  inside the actual contact by construction, so a distance there says that the actual
  footholds or their timing differ from the plan (a swing foot still loaded, a foot that
  moved or turned).
* Solver health: DMPC iterations, non-converged steps, NaN flags.
* Lost contact, in the reduced simulation: ``contact_lost_steps``, the steps whose motion
  needs the ground to pull (normal force at or below CONTACT_FLOOR); their CoP and nu are
  the floored quotients of :func:`jaxdmpc.reduced_sim.contact`, kept in the figures (in the
  thousands: they stand out) and counted here so that a table need not be read for them.
"""

from __future__ import annotations

import numpy as np

from . import support
from .gait import ZMPReference, in_window
from .support import SOLE_HALF as SOLE_HALF

CRITICAL_WINDOW = 0.6  # s after each push onset: the paper's critical intervals (~2.0 s, 3.0 s)
LOADED_FORCE = 1.0  # N: a sole carrying more normal force than this is loaded (in contact:
# sim.measure's CONTACT_FORCE_MIN is this value; defined here, where no MuJoCo import is needed)
# A sole whose friction use is at least this slides. Sliding contacts measure 1.0000 (a box on
# a plane, MuJoCo C: every step of a 0.6 m g push at mu = 0.5); a sticking box at 98 % of its
# friction limit measures a median of 0.983 (sim.measure's note). 1e-3 below 1 leaves room for
# float32 rounding of the pyramid's row forces (about 1e-6 relative).
FRICTION_SATURATED = 0.999
# A CoP farther than this from the planned support counts as outside it (the metrics'
# ``cop_outside_support_time``). The reduced model's CoP is its exact ZMP, in float32 (about
# 1e-7 m of rounding at the walk's 1 m scale): 0.1 mm is rounding-free. MJX's is measured from
# the soft contacts: the main job's DMPC and ZMP-preview walks, which keep to the planned
# footholds, read up to 0.33 and 0.42 mm outside them (experiments/results/main_job_cpu), so
# 1 mm counts a real departure from the plan, not the contact's spread.
OUTSIDE_SUPPORT_REDUCED = 1e-4  # m
OUTSIDE_SUPPORT_MJX = 1e-3  # m
# N: the reduced model's normal force is floored here (jaxdmpc.reduced_sim.contact): a
# positive floor keeps the CoP and nu finite, and at or below it the contact is lost (any
# real ground reaction of the 33 kg model is hundreds of newtons: M g = 324 N)
CONTACT_FLOOR = 1e-6


def fmt(value, spec: str = ".1f", scale: float = 1.0) -> str:
    """``value * scale`` formatted by ``spec``; '-' where it was not measured (None or NaN,
    e.g. a critical-window metric of an unpushed walk)."""
    if value is None or not np.isfinite(value):
        return "-"
    return format(scale * value, spec)


def support_distance(ref: ZMPReference, k: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Distance (T,), m, of the points p (T, 2) to the planned support at steps k; 0 inside.

    The support is the stance sole's rectangle (half-size ``SOLE_HALF`` around the foot of the
    gait) and, in double support, the convex hull of both soles, the distance in closed form
    (:mod:`jaxdmpc.support`). The soles' bounding box, used before, counted points up to 55 mm
    outside the hull as inside (its open corners at 3.32 s of the default walk).
    """
    return support.distance(ref, k, p)


def rollout_metrics(rec, ref: ZMPReference, dt: float, push_times, mu_true: float) -> dict:
    """Metrics of one rollout as a JSON-ready dict (floats and ints only)."""
    cop = np.asarray(rec.cop, float)
    zr = np.asarray(rec.zmp_ref, float)
    nu = np.asarray(rec.nu, float)
    z = np.asarray(rec.z, float)[:, 0]
    T = cop.shape[0]
    t = np.arange(T) * dt
    err = np.linalg.norm(cop - zr, axis=-1)
    crit = np.zeros(T, bool)
    for tp in push_times:
        crit |= in_window(t, tp, CRITICAL_WINDOW)
    out = support_distance(ref, np.minimum(np.arange(T), len(ref.t) - 1), cop)
    finite = bool(np.isfinite(cop).all() and np.isfinite(nu).all() and np.isfinite(z).all())
    flags = np.asarray(rec.flags)
    iters = np.asarray(rec.iterations)
    m = {
        "cop_rms": float(np.sqrt(np.mean(err**2))),
        "cop_max": float(np.max(err)),
        "cop_rms_critical": float(np.sqrt(np.mean(err[crit] ** 2))) if crit.any() else None,
        "cop_max_critical": float(np.max(err[crit])) if crit.any() else None,
        "nu_max": float(np.max(nu)),
        "nu_max_critical": float(np.max(nu[crit])) if crit.any() else None,
        "slip_time": float(np.sum(nu > mu_true) * dt),
        "com_height_min": float(np.min(z)),
        "com_height_max": float(np.max(z)),
        "com_height_range": float(np.ptp(z)),
        "cop_outside_support_max": float(np.max(out)),
        "cop_outside_support_time": float(np.sum(out > OUTSIDE_SUPPORT_REDUCED) * dt),
        "finite": finite,
        "solver_iterations_mean": float(np.mean(iters)),
        "solver_iterations_max": int(np.max(iters)),
        "solver_not_converged_steps": int(np.sum((iters > 0) & ~flags[:, 0])),
        "solver_nonfinite_steps": int(np.sum(flags[:, 2])),
        "contact_lost_steps": int(np.sum(np.asarray(rec.normal, float) <= CONTACT_FLOOR)),
    }
    return m


def closed_loop_metrics(
    roll,
    zmp_ref: np.ndarray,
    ref: ZMPReference,
    dt: float,
    push_times,
    com_height: float,
) -> dict:
    """Metrics of one MJX rollout (:class:`jaxdmpc.sim.closed_loop.Rollout`, numpy leaves).

    Beyond :func:`rollout_metrics`' figures of merit: foot slip (distance travelled by each
    sole while it carries more than ``LOADED_FORCE`` and its friction is saturated, m), foot
    travel (the same while loaded at all: slip and soft-contact creep), fall and survival time,
    whole-body QP health (non-converged and failed steps) and the stop flag. Metrics of a
    walk that fell are computed over its survival span only (the controllers' health over
    the planner calls and QP steps of that span too), so that a fall does not show up as a
    CoP "tracking error" of a robot lying on the floor. The CoP tracking, nu, CoM-height and
    slip figures leave out the first 0.1 s, where the soles settle into the floor; the CoP's
    distance to the support (``cop_outside_support_*``) is over the whole span. No floor friction is
    needed: the slips are read from the friction pyramid (module note). ``finite``: every
    recorded CoP, nu and CoM height is finite; a non-finite physics state is never recorded
    (the rollout is stopped and frozen at the last finite one: ``stopped``), so ``finite`` is
    0 only where a finite state measured a non-finite signal.
    """
    s = roll.steps
    T = s.cop.shape[0]
    t = np.arange(T) * dt
    fallen = np.asarray(s.fallen, bool)
    stopped = np.asarray(s.stopped, bool)
    alive = ~(fallen | stopped)
    n_alive = int(np.argmin(alive)) if not alive.all() else T
    span = slice(0, max(n_alive, 1))
    cop = np.asarray(s.cop, float)[span]
    zr = np.asarray(zmp_ref, float)[:T][span]
    nu = np.asarray(s.nu, float)[span]
    z = np.asarray(s.com, float)[span, 0, 2]
    tt = t[span]
    err = np.linalg.norm(cop - zr, axis=-1)
    crit = np.zeros(tt.shape, bool)
    for tp in push_times:
        crit |= in_window(tt, tp, CRITICAL_WINDOW)
    out = support_distance(ref, np.minimum(np.arange(len(tt)), len(ref.t) - 1), cop)
    ff = np.asarray(s.foot_force, float)[span]
    loaded = ff[..., 2] > LOADED_FORCE  # (T, 2)
    sliding = loaded & (np.asarray(s.friction_use, float)[span] >= FRICTION_SATURATED)
    speed = np.linalg.norm(np.asarray(s.foot_vel, float)[span, :, :2], axis=-1)  # (T, 2)
    settle = tt >= 0.1  # the first 0.1 s: the soles settle into the floor
    if not settle.any():  # a walk that ended within 0.1 s: measured over what there is
        settle = np.ones_like(settle)
    travel = np.sum(speed * (loaded & settle[:, None]), axis=0) * dt  # (2,)
    slip = np.sum(speed * (sliding & settle[:, None]), axis=0) * dt
    plans = roll.plans
    # the planner's calls of the survival span (one a planner period, from t = 0)
    J = np.asarray(plans.iterations).shape[0]
    calls = slice(0, max(1, -(-max(n_alive, 1) * J // T)))
    iters = np.asarray(plans.iterations)[calls]
    flags = np.asarray(plans.flags)[calls]
    zs = z[settle]
    finite = bool(np.isfinite(cop).all() and np.isfinite(nu).all() and np.isfinite(z).all())
    # a window the fall (or stop) cut short is not measured: its few samples before the fall
    # would be compared with another walk's whole window (and flatter it)
    # (in_window's slack: 1.1 + 0.6 s is 1.7000000000000002 > 850 * 0.002, which voided a
    # window measured in full before a fall at its first step after)
    cut = n_alive < T and any(
        in_window(t, tp, CRITICAL_WINDOW)[n_alive:].any() for tp in push_times
    )
    crit_any = bool(crit.any()) and not cut
    return {
        "fallen": bool(fallen.any()),
        "fall_time": float(t[np.argmax(fallen)]) if fallen.any() else None,
        "survival_time": float(n_alive * dt),
        "stopped": bool(stopped.any()),
        "cop_rms": float(np.sqrt(np.mean(err[settle] ** 2))),
        "cop_max": float(np.max(err[settle])),
        "cop_rms_critical": float(np.sqrt(np.mean(err[crit] ** 2))) if crit_any else None,
        "cop_max_critical": float(np.max(err[crit])) if crit_any else None,
        "nu_max": float(np.max(nu[settle])),
        "nu_max_critical": float(np.max(nu[crit])) if crit_any else None,
        "slip_time": float(np.sum(sliding[settle].any(-1)) * dt),
        "foot_slip_left": float(slip[0]),
        "foot_slip_right": float(slip[1]),
        "foot_travel_left": float(travel[0]),
        "foot_travel_right": float(travel[1]),
        "com_height_min": float(np.min(zs)),
        "com_height_max": float(np.max(zs)),
        "com_height_range": float(np.ptp(zs)),
        "com_height_nominal": float(com_height),
        "cop_outside_support_max": float(np.max(out)),
        "cop_outside_support_time": float(np.sum(out > OUTSIDE_SUPPORT_MJX) * dt),
        "wbc_not_converged_steps": int(np.sum(~np.asarray(s.wbc_converged, bool)[span])),
        "wbc_failed_steps": int(np.sum(np.asarray(s.wbc_failed, bool)[span])),
        "planner_failed_calls": int(np.sum(np.asarray(plans.failed, bool)[calls])),
        "solver_iterations_mean": float(np.mean(iters)),
        "solver_iterations_max": int(np.max(iters)),
        "solver_not_converged_steps": int(np.sum((iters > 0) & ~flags[:, 0])),
        "solver_nonfinite_steps": int(np.sum(flags[:, 2])),
        "finite": finite,
    }
