r"""Footstep plan to ZMP reference for straight walking.

A :class:`WalkPlan` describes ``n_steps`` steps of length ``step_length`` (m) along +x, feet
centred at :math:`y = \pm w/2` (``step_width = w``, m). The right foot swings first; the last
step brings the trailing foot beside the leading one. Time (s) is cut into segments:

.. math::

    \underbrace{[0, T_0)}_{\text{initial DS}}\;
    \underbrace{[t_i, t_i + (1 - \rho) T)}_{\text{SS of step } i}\;
    \underbrace{[t_i + (1 - \rho) T, t_i + T)}_{\text{DS of step } i}\;
    \underbrace{[t_{n+1}, t_{n+1} + T_f)}_{\text{final DS}},
    \qquad t_i = T_0 + (i - 1) T,                                                   \tag{G1}

with :math:`T` = ``step_period``, :math:`\rho` = ``double_support_ratio``, :math:`T_0`, :math:`T_f`
the initial and final double supports. The ZMP reference (m) is the centre of the support:

.. math::

    p^{ref}(t) = \begin{cases}
      s_i & \text{single support of step } i \text{ (stance-foot centre)},\\
      s_i + \tfrac{t - t_i - (1-\rho)T}{\rho T}\,(s_{i+1} - s_i)
          & \text{double support of step } i,
    \end{cases}                                                                      \tag{G2}

where :math:`s_i` is the stance-foot centre of step :math:`i` and :math:`s_{n+1}` the midpoint
of the final feet. In the initial double support the reference rests at the midpoint
:math:`s_0` of the initial feet, then moves linearly to :math:`s_1` over its last
:math:`T_s = \min(T_0, \rho T)` seconds at the slope :math:`w / (2 T_s)`. The reference is
continuous when :math:`\rho > 0` and :math:`T_0 > 0`; after the plan the last value is held.

The swing foot (m) moves with phase :math:`\phi \in [0, 1]` over the single support,

.. math::

    f(\phi) = f^{-} + (f^{+} - f^{-})\,(10\phi^3 - 15\phi^4 + 6\phi^5),\qquad
    z(\phi) = 64\,h\,\phi^3 (1 - \phi)^3,                                           \tag{G3}

a quintic with zero velocity and acceleration at lift-off and touch-down, and a lift profile
that is 0 (with zero velocity and acceleration) at both ends and :math:`h` at mid-swing.

Everything here is an offline plan in numpy float64; :func:`preview_window` is the one
jit-friendly piece, used by the planners inside their scans.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Integral
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdmpc.errors import ConfigError, check_real

DOUBLE = 0
"""Support code: both feet on the ground (also 'no swing foot')."""
LEFT = 1
"""Support code: left stance (or: the left foot swings, for swing ids)."""
RIGHT = 2
"""Support code: right stance (or: the right foot swings, for swing ids)."""

_EPS_T = 1e-9  # s; sampled times k*dt land within rounding of the segment boundaries (G1).


def in_window(t: np.ndarray, start: float, duration: float) -> np.ndarray:
    """Which sampled times ``t`` (s, e.g. ``k * dt``) lie in ``[start, start + duration)``.

    Both ends within ``_EPS_T`` of rounding: a sample time and a boundary that are equal in
    decimal can differ by an ulp in floating point (``30 * 0.01 = 0.3`` but ``0.2 + 0.1 =
    0.30000000000000004``; ``120 * 0.01 = 1.2`` but ``1.1 + 0.1 = 1.2000000000000002``),
    which exact comparisons turn into a sample more or fewer: a 0.1 s push at 0.2 s would act
    for 11 samples of 0.01 s instead of 10, a 0.6 s window at 1.1 s of 0.002 s cover 301.
    """
    t = np.asarray(t, dtype=np.float64)
    return (t >= start - _EPS_T) & (t < start + duration - _EPS_T)


def push_profile(t: np.ndarray, pushes, amplitude: float) -> np.ndarray:
    """Rectangular pushes (``t``, ``duration``, ``force`` (3,) in N) sampled at ``t``.

    Returns:
      shape=(len(t), 3), N: the sum of the pushes acting at each sample (:func:`in_window`),
      scaled by ``amplitude``.
    """
    F = np.zeros((len(t), 3))
    for p in pushes:
        F[in_window(t, p.t, p.duration)] += amplitude * np.asarray(p.force, float)
    return F


@dataclass(frozen=True)
class WalkPlan:
    """Straight walk on flat ground.

    Attributes:
      step_length: forward advance of each step, m (may be 0 for stepping in place).
      step_width: lateral distance between the feet centres, m.
      step_period: duration of one step (single + double support), s.
      double_support_ratio: share of ``step_period`` in double support, in [0, 1).
      n_steps: number of steps (static), the last one closes the feet side by side.
      initial_double_support: standing on both feet before the first step, s.
      final_double_support: standing on both feet after the last step, s.
    """

    step_length: float = 0.06
    step_width: float = 0.136
    step_period: float = 0.8
    double_support_ratio: float = 0.2
    n_steps: int = 6
    initial_double_support: float = 1.0
    final_double_support: float = 1.0

    def __post_init__(self):
        sl = self.step_length
        check_real("walk.step_length", sl, unit="(m)")
        check_real("walk.step_width", self.step_width, 0.0)
        check_real("walk.step_period", self.step_period, 0.0)
        r = self.double_support_ratio
        check_real("walk.double_support_ratio", r, 0.0, 1.0, low_open=False, what="a real number")
        n = self.n_steps
        if not (isinstance(n, Integral) and not isinstance(n, bool) and n >= 0):
            raise ConfigError("walk.n_steps", n, "an integer >= 0")
        check_real("walk.initial_double_support", self.initial_double_support, 0.0, low_open=False)
        check_real("walk.final_double_support", self.final_double_support, 0.0, low_open=False)

    @property
    def single_support(self) -> float:
        """Single-support duration of one step, s."""
        return (1.0 - self.double_support_ratio) * self.step_period

    @property
    def double_support(self) -> float:
        """Double-support duration of one step, s."""
        return self.double_support_ratio * self.step_period

    @property
    def duration(self) -> float:
        """Length of the whole plan (G1), s."""
        return (
            self.initial_double_support
            + self.n_steps * self.step_period
            + self.final_double_support
        )


class ZMPReference(NamedTuple):
    """A sampled walk (numpy float64 / int64 arrays).

    Attributes:
      t: shape=(T,), sample times k * dt, s.
      zmp: shape=(T, 2), ZMP reference (G2), m.
      phase: shape=(T,), support code: ``DOUBLE`` 0, ``LEFT`` 1 stance, ``RIGHT`` 2 stance.
      left: shape=(T, 2), left-foot centre in the ground plane, m (moves along (G3) in swing).
      right: shape=(T, 2), right-foot centre in the ground plane, m.
      swing_foot: shape=(T,), ``LEFT`` / ``RIGHT`` for the swinging foot, ``DOUBLE`` if none.
      swing_phase: shape=(T,), swing phase in [0, 1] during single support, 0 otherwise.
    """

    t: np.ndarray
    zmp: np.ndarray
    phase: np.ndarray
    left: np.ndarray
    right: np.ndarray
    swing_foot: np.ndarray
    swing_phase: np.ndarray


def footsteps(plan: WalkPlan) -> np.ndarray:
    """Foot placements: shape=(n_steps + 2, 2), rows (x, y) in m.

    Row 0 is the initial left foot, row 1 the initial right foot, row ``1 + i`` the placement
    of step ``i`` (the right foot for odd ``i``, the left for even ``i``). Step ``i < n``
    lands at ``x = i * step_length``; the last step lands beside the other foot.
    """
    half = 0.5 * plan.step_width
    rows = [(0.0, half), (0.0, -half)]
    n = plan.n_steps
    for i in range(1, n + 1):
        x = i * plan.step_length if i < n else (n - 1) * plan.step_length
        rows.append((x, -half if i % 2 == 1 else half))
    return np.asarray(rows, dtype=np.float64).reshape(n + 2, 2)


def _segments(plan: WalkPlan) -> dict[str, np.ndarray]:
    """Segments of (G1) with the ZMP end points (G2) and the feet before/after each one."""
    steps = footsteps(plan)
    n, period = plan.n_steps, plan.step_period
    t_ss, t_ds, t0 = plan.single_support, plan.double_support, plan.initial_double_support
    left, right = steps[0], steps[1]
    mid0 = 0.5 * (left + right)
    t_shift = min(t0, t_ds) if n > 0 else 0.0
    first_stance = left if n > 0 else mid0
    # (start, end, phase, zmp start, zmp end, swing id, tracked foot id,
    #  left start, left end, right start, right end); feet move only in single support.
    segs = [
        (0.0, t0 - t_shift, DOUBLE, mid0, mid0, DOUBLE, RIGHT, left, left, right, right),
        (t0 - t_shift, t0, DOUBLE, mid0, first_stance, DOUBLE, RIGHT,
         left, left, right, right),
    ]  # fmt: skip
    tracked = RIGHT
    for i in range(1, n + 1):
        ti = t0 + (i - 1) * period
        swing = RIGHT if i % 2 == 1 else LEFT
        new_left, new_right = (left, steps[1 + i]) if swing == RIGHT else (steps[1 + i], right)
        s_i = left if swing == RIGHT else right
        s_next = steps[1 + i] if i < n else 0.5 * (new_left + new_right)
        segs.append(
            (ti, ti + t_ss, LEFT if swing == RIGHT else RIGHT, s_i, s_i, swing, swing,
             left, new_left, right, new_right)
        )  # fmt: skip
        left, right = new_left, new_right
        segs.append(
            (ti + t_ss, ti + period, DOUBLE, s_i, s_next, DOUBLE, swing,
             left, left, right, right)
        )  # fmt: skip
        tracked = swing
    end = 0.5 * (left + right)
    t_end = t0 + n * period
    segs.append((t_end, np.inf, DOUBLE, end, end, DOUBLE, tracked, left, left, right, right))
    names = ("t0", "t1", "phase", "z0", "z1", "swing", "tracked", "l0", "l1", "r0", "r1")
    cols = zip(*segs, strict=True)
    return {k: np.asarray(v) for k, v in zip(names, cols, strict=True)}


def _quintic(phi: np.ndarray) -> np.ndarray:
    return phi**3 * (10.0 - 15.0 * phi + 6.0 * phi**2)


def _evaluate(plan: WalkPlan, t: np.ndarray):
    seg = _segments(plan)
    # Zero-length segments share their start with the next one; side="right" skips them.
    idx = np.clip(np.searchsorted(seg["t0"], t + _EPS_T, side="right") - 1, 0, None)
    t0, t1 = seg["t0"][idx], seg["t1"][idx]
    span = np.where(np.isfinite(t1), t1 - t0, 1.0)
    tau = np.where(np.isfinite(t1) & (span > 0), np.clip((t - t0) / span, 0.0, 1.0), 0.0)
    lin = tau[:, None]
    zmp = seg["z0"][idx] + (seg["z1"][idx] - seg["z0"][idx]) * lin
    s = _quintic(tau)[:, None]
    left = seg["l0"][idx] + (seg["l1"][idx] - seg["l0"][idx]) * s
    right = seg["r0"][idx] + (seg["r1"][idx] - seg["r0"][idx]) * s
    phase = seg["phase"][idx].astype(np.int64)
    swing = seg["swing"][idx].astype(np.int64)
    swing_phase = np.where(swing != DOUBLE, tau, 0.0)
    return zmp, phase, left, right, swing, swing_phase, seg["tracked"][idx]


def _times(t_array) -> np.ndarray:
    t = np.asarray(t_array, dtype=np.float64)
    if t.ndim != 1:
        raise ConfigError("gait.t", f"shape {t.shape}", "a 1-D array of finite times in s")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise ConfigError(f"gait.t[{bad[0]}]", float(t[bad[0]]), "a finite time in s")
    return t


def zmp_reference(plan: WalkPlan, dt: float, duration: float | None = None) -> ZMPReference:
    """Sample the ZMP reference (G2) and the feet at ``t_k = k * dt``.

    Args:
      plan: the walk.
      dt: sampling period, s (> 0).
      duration: sampled span, s; defaults to ``plan.duration``. Longer spans hold the final
        values, so pass ``plan.duration + N * dt`` to preview ``N`` samples past the end.

    Returns:
      A :class:`ZMPReference` with ``T = floor(duration / dt) + 1`` samples.
    """
    check_real("gait.dt", dt, 0.0, what="a finite sampling period", unit="(s)")
    duration = plan.duration if duration is None else duration
    check_real(
        "gait.duration", duration, 0.0, low_open=False, what="a finite duration", unit="(s) or None"
    )
    n_samples = int(math.floor(duration / dt + _EPS_T)) + 1
    t = np.arange(n_samples, dtype=np.float64) * dt
    zmp, phase, left, right, swing, swing_phase, _ = _evaluate(plan, t)
    return ZMPReference(t, zmp, phase, left, right, swing, swing_phase)


def sample(plan: WalkPlan, t_array) -> ZMPReference:
    """The walk (G2)-(G3) at arbitrary times ``t_array`` (s, 1-D), e.g. a preview grid that
    starts between samples. Same fields as :func:`zmp_reference`."""
    t = _times(t_array)
    zmp, phase, left, right, swing, swing_phase, _ = _evaluate(plan, t)
    return ZMPReference(t, zmp, phase, left, right, swing, swing_phase)


def swing_foot_position(plan: WalkPlan, t_array, lift_height: float = 0.03) -> np.ndarray:
    """Swing-foot position (G3): shape=(T, 3), (x, y, z) in m at times ``t_array`` (s).

    In single support this is the swinging foot; in double support it is the foot that
    swung last (before the first step: the right foot, which swings first), resting on the
    ground. The curve is continuous through each swing and its touch-down; at the next
    lift-off it switches to the other foot (use ``ZMPReference.left``/``right`` for both
    feet's ground-plane paths).
    """
    check_real("gait.lift_height", lift_height, 0.0, low_open=False)
    t = _times(t_array)
    _, _, left, right, swing, swing_phase, tracked = _evaluate(plan, t)
    xy = np.where((tracked == LEFT)[:, None], left, right)
    phi = swing_phase
    z = np.where(swing != DOUBLE, 64.0 * lift_height * phi**3 * (1.0 - phi) ** 3, 0.0)
    return np.concatenate([xy, z[:, None]], axis=1)


def preview_window(
    ref_zmp: jnp.ndarray, k: jnp.ndarray | int, n: int, *, include_current: bool = False
) -> jnp.ndarray:
    """Rows ``k+1 .. k+n`` of ``ref_zmp`` (rows past the end repeat the last row).

    Args:
      ref_zmp: shape=(T, ...), a sampled reference (e.g. ``ZMPReference.zmp``).
      k: current sample index; may be traced (inside ``lax.scan``), clamped to [0, T-1].
      n: window length (static).
      include_current: also return row ``k`` first, giving shape=(n + 1, ...), the window
        that :func:`jaxdmpc.baselines.zmp_preview.step` takes.

    Returns:
      shape=(n, ...) or (n + 1, ...), same dtype as ``ref_zmp``.
    """
    ref = jnp.asarray(ref_zmp)
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ConfigError("gait.preview_window.n", n, "an integer >= 1")
    n = int(n)
    pad = jnp.broadcast_to(ref[-1:], (n,) + ref.shape[1:])
    padded = jnp.concatenate([ref, pad], axis=0)
    k = jnp.clip(jnp.asarray(k, jnp.int32), 0, ref.shape[0] - 1)
    start = k if include_current else k + 1
    size = n + 1 if include_current else n
    starts = (start,) + (0,) * (ref.ndim - 1)
    return jax.lax.dynamic_slice(padded, starts, (size,) + ref.shape[1:])
