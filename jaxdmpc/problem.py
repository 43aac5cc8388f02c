r"""The DMPC problem data: static settings, traced weights, and one measured instance.

Static (:class:`DMPCConfig`, hashable, part of the compiled program): the sampling period,
the horizons n_b, n_s, n_t and the preview length N, iteration counts, the solver scheme.
Traced (:class:`Weights`, :class:`PreviewProblem`): every weight, the friction estimate mu,
mass, inertia, references and the measured state, so that a sweep ``vmap``-s over them
without recompiling.

Horizon rules (section IV.A): ``N = max(n_b, n_s)`` is the preview length of problem (11a);
every horizon is at least 1 step (and at most 10000, :data:`INT_BOUNDS`); ``n_t <= N``
because the torso stage (11b) reads the first n_t steps of U*, V*.

Units: dt in s; mass in kg; inertia in kg m^2; gravity in m/s^2; mu dimensionless.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ConfigError, StateError, check_real, is_real

Scheme = Literal["dual", "admm"]
Preconditioner = Literal["gauss_newton", "none"]

GRAVITY = 9.81

# Upper bounds of the integer DMPC settings. Each is far past any useful value and far below
# 2**31, so that a typo (3000000000) is a ConfigError here and not an OverflowError in jit.
# max_iter: the iteration log holds max_iter entries per field and instance (int32 counters);
# 1e5 iterations at ~1 ms each is minutes per solve of a controller replanning every 25 ms.
# metric_period: the same bound; any period >= max_iter already means "once, at the first
# guess", and the log buffer is allocated in blocks of metric_period (a larger one only costs
# memory). Horizons: the dense preview and the metrics are N x N; 1e4 steps is 400 MB per
# float32 matrix and 250 s of preview at the default dt. ls_max: 1000 halvings shrink the step
# below float32's range for any ls_beta <= 0.9, and line_search="parallel" evaluates all
# ls_max + 1 trials at once.
# dmpc.metric_first_blocks: each is its own loop of at most one trip in the compiled solve.
MAX_FIRST_BLOCKS = 8
INT_BOUNDS = {
    "n_preview": 10_000,
    "n_b": 10_000,
    "n_s": 10_000,
    "n_t": 10_000,
    "max_iter": 100_000,
    "ls_max": 1_000,
    "metric_period": 100_000,
}


# The settings the fused kernel (jaxdmpc.fused) implements, each with its allowed values; any
# other value of these fields needs dmpc.kernel = "xla". Its line search
# runs the trials one after another inside one program, where no batch waits for its worst
# instance; "ray" (the default) and "sequential" both take the first sufficient trial, so it
# accepts both.
FUSED_KERNEL_SETTINGS = {
    "scheme": ("admm",),
    "line_search": ("ray", "sequential"),
    "bound_step": ("two_metric",),
    "preconditioner": ("gauss_newton",),
}


@dataclasses.dataclass(frozen=True)
class DMPCConfig:
    """Static settings of the DMPC (compiled into the program).

    Attributes:
      dt: preview sampling period, s.
      n_preview: N, the preview length of problem (11a), steps; must equal max(n_b, n_s).
      n_b: horizon of the balance cost G^b (5), steps.
      n_s: horizon of the slippage cost G^s (6), steps.
      n_t: horizon of the tip-over cost G^t (4), steps; at most N.
      max_iter: number of dual-decomposition iterations run by the ``lax.scan``.
      scheme: ``"dual"`` (the paper's dual decomposition (13)) or ``"admm"`` (augmented
        Lagrangian variant).
      preconditioner: ``"gauss_newton"`` (scaled projected gradient, metric from the
        Gauss-Newton curvature at the first guess, rebuilt every ``metric_period``
        iterations) or ``"none"`` (plain gradient, Fig. 4).
      ls_max: maximum number of backtracking halvings per subproblem step.
      ls_beta: backtracking factor.
      ls_sigma: Armijo sufficient-decrease constant.
      line_search: ``"ray"`` (the default: J^b and G^s along the search ray in closed form,
        every trial for the cost of one, the first sufficient taken; the exact trials one
        after another only where the projector on (2) acts on the ray:
        :func:`jaxdmpc.dual_decomposition._projected_step`), ``"sequential"`` (one trial
        after another in a ``while_loop``, stopping at the first sufficient decrease: under
        ``vmap`` the loop runs as long as the batch's worst instance) or ``"parallel"`` (all
        ls_max + 1 trial steps evaluated at once, the first sufficient one taken). All three
        accept the same step up to float32 rounding of the trial costs; ``"ray"`` forms the
        changes of J^b and G^s without cancelling two evaluations, so a change below J's
        rounding reads as none, not as a few ulps of noise that rejects the trial
        (BENCHMARKS.md, "The line search along the ray").
      tol_consensus: stop when both relative consensus residuals are below this.
      tol_stationarity: ... and both relative projected-gradient steps are below this.
      accel_margin: constraint (2) is enforced as ``z'' >= -g + accel_margin`` (m/s^2), the
        strict inequality made closed.
      preview_method: ``"cumsum"`` or ``"dense"``, see :mod:`jaxdmpc.preview`.
      metric_period: the scaled-gradient metrics are rebuilt every this many iterations
        (1: every iteration, >= max_iter: once at the first guess).
      metric_first_blocks: the lengths of the first metric blocks, after which the metrics
        are rebuilt every ``metric_period`` iterations: (f1, f2) rebuilds at 0, f1, f1 + f2,
        then every ``metric_period``; (): every ``metric_period`` from 0. The default (3, 6)
        with period 3 rebuilds at 0, 3, 9, 12, 15, ...: the balance metric moves most
        between the first two rebuilds (experiments/metric_drift.py), and the one at 6 is
        the least useful. On an H100 at batch 524288 it solved 1.17x faster than period 3
        (5.875e5 against 5.007e5 solves/s, none unconverged either way; 9.14 iterations a
        solve against 9.09; BENCHMARKS.md, "The default metric schedule"). The fused kernel
        runs the same schedule.
      dual_step: factor on the dual Newton step of the paper's scheme (1: the full step).
        The default 0.5 damps the dual ascent: with the full step the iteration can cycle
        (one primal step per dual step on a nonconvex objective) and stop far from the
        optimum (float32, default horizons: lateral_0.6 not converged in 50 iterations;
        n_b = 10, n_s = 16: 4.4 times the optimum cost after 200), where 0.5 converges on
        every benchmark state of the default horizons in 19-24 (experiments/dual_step.py).
      admm_adaptive: adapt rho by residual balancing (``scheme="admm"``).
      admm_relaxation: over-relaxation factor of ADMM, in (0, 2); 1 is plain ADMM.
      bound_step: how a step meets constraint (2): ``"two_metric"`` (Bertsekas' two-metric
        projection, :func:`preconditioning.two_metric`: the bound-active accelerations take a
        diagonally scaled gradient step, the rest the metric's step; fixed points are KKT
        points) or ``"project"`` (the metric's step clipped by the projector, Fig. 4 as
        written: where (2) binds its fixed points are not optimal). The first guess's height
        QP and the stop at the dtype's precision are the same in both.
      kernel: the code that runs the solve where a simulation or sweep calls it: ``"xla"``
        (:func:`jaxdmpc.dual_decomposition.solve`, vmapped by XLA) or ``"fused"``
        (:func:`jaxdmpc.fused.solve`: on a GPU one Pallas program per instance runs the
        whole solve; elsewhere the same code vmapped by XLA, slower). The two give the same
        solution to float32 rounding (``tests/test_fused.py``); ``"fused"`` implements the
        settings of :data:`FUSED_KERNEL_SETTINGS` only and keeps no iteration log.
    """

    dt: float = 0.025
    n_preview: int = 40
    n_b: int = 40
    n_s: int = 10
    n_t: int = 10
    max_iter: int = 50
    scheme: Scheme = "admm"
    preconditioner: Preconditioner = "gauss_newton"
    ls_max: int = 12
    ls_beta: float = 0.5
    ls_sigma: float = 1e-4
    line_search: Literal["sequential", "parallel", "ray"] = "ray"
    tol_consensus: float = 1e-3
    tol_stationarity: float = 5e-4
    accel_margin: float = 0.5
    preview_method: Literal["dense", "cumsum"] = "dense"
    metric_period: int = 3
    metric_first_blocks: tuple[int, ...] = (3, 6)
    dual_step: float = 0.5
    admm_adaptive: bool = False
    admm_relaxation: float = 1.5
    bound_step: Literal["two_metric", "project"] = "two_metric"
    kernel: Literal["xla", "fused"] = "xla"

    def __post_init__(self):
        check_real("dmpc.dt", self.dt, 0.0, what="a finite period", unit="s")
        for name, high in INT_BOUNDS.items():
            v = getattr(self, name)
            _check(
                isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= high,
                f"dmpc.{name}",
                v,
                f"an integer in [1, {high}]",
            )
        v = self.metric_first_blocks
        high = INT_BOUNDS["metric_period"]
        _check(
            isinstance(v, tuple | list)
            and len(v) <= MAX_FIRST_BLOCKS
            and all(isinstance(b, int) and not isinstance(b, bool) and 1 <= b <= high for b in v),
            "dmpc.metric_first_blocks",
            v,
            f"a list of at most {MAX_FIRST_BLOCKS} integers in [1, {high}] ([]: every "
            "dmpc.metric_period from the start)",
        )
        object.__setattr__(self, "metric_first_blocks", tuple(v))
        N = self.n_preview
        for name in ("n_b", "n_s", "n_t"):
            v = getattr(self, name)
            _check(v <= N, f"dmpc.{name}", v, f"a horizon <= n_preview = {N}")
        _check(
            max(self.n_b, self.n_s) == N,
            "dmpc.n_preview",
            N,
            f"N = max(n_b, n_s) = {max(self.n_b, self.n_s)} (section IV.A)",
        )
        _check(self.scheme in ("dual", "admm"), "dmpc.scheme", self.scheme, "'dual' or 'admm'")
        _check(
            self.preconditioner in ("gauss_newton", "none"),
            "dmpc.preconditioner",
            self.preconditioner,
            "'gauss_newton' or 'none'",
        )
        _check(
            self.preview_method in ("dense", "cumsum"),
            "dmpc.preview_method",
            self.preview_method,
            "'dense' or 'cumsum'",
        )
        _check(
            isinstance(self.admm_adaptive, bool),
            "dmpc.admm_adaptive",
            self.admm_adaptive,
            "true or false",
        )
        check_real("dmpc.admm_relaxation", self.admm_relaxation, 0.0, 2.0, what="a factor")
        _check(
            self.line_search in ("sequential", "parallel", "ray"),
            "dmpc.line_search",
            self.line_search,
            "'sequential', 'parallel' or 'ray'",
        )
        _check(
            self.bound_step in ("two_metric", "project"),
            "dmpc.bound_step",
            self.bound_step,
            "'two_metric' or 'project'",
        )
        _check(self.kernel in ("xla", "fused"), "dmpc.kernel", self.kernel, "'xla' or 'fused'")
        if self.kernel == "fused":
            for name, allowed in FUSED_KERNEL_SETTINGS.items():
                got = getattr(self, name)
                values = " or ".join(repr(v) for v in allowed)
                why = f"{values} (the fused kernel's; otherwise dmpc.kernel = 'xla')"
                _check(got in allowed, f"dmpc.{name}", got, why)
        check_real("dmpc.ls_beta", self.ls_beta, 0.0, 1.0, what="a factor")
        check_real("dmpc.ls_sigma", self.ls_sigma, 0.0, 0.5, what="a constant")
        for name in ("tol_consensus", "tol_stationarity"):
            check_real(f"dmpc.{name}", getattr(self, name), 0.0, what="a finite tolerance")
        check_real(
            "dmpc.dual_step",
            self.dual_step,
            0.0,
            what="a finite factor",
            unit="(the dual ascent (14c), (14d))",
        )
        check_real(
            "dmpc.accel_margin",
            self.accel_margin,
            0.0,
            GRAVITY,
            low_open=False,
            what="a margin",
            unit="m/s^2",
        )

    @property
    def metric_blocks_start(self) -> tuple[int, ...]:
        """Where each of ``metric_first_blocks`` starts, and after them where the periodic
        blocks start: (0, f1, f1 + f2, ..., F), F their sum (``(0,)`` for none)."""
        return tuple(int(x) for x in np.cumsum((0, *self.metric_first_blocks)))

    def metric_schedule_after(self, k: int) -> DMPCConfig:
        """The config that continues a solve from a block end ``k`` (a later pass of
        :func:`jaxdmpc.many.solve_many`, ``max_iter`` unchanged): the first blocks not yet
        run, then ``metric_period``."""
        starts = self.metric_blocks_start
        rest = tuple(b for b, s in zip(self.metric_first_blocks, starts, strict=False) if s >= k)
        return dataclasses.replace(self, metric_first_blocks=rest)

    @property
    def n_couple(self) -> int:
        """n = min(n_b, n_s), the coupled part of the horizon (problem (12))."""
        return min(self.n_b, self.n_s)

    @classmethod
    def from_seconds(cls, dt: float, t_b: float, t_s: float, t_t: float, **kw) -> DMPCConfig:
        """Build a config from horizons in seconds (rounded to whole steps)."""
        check_real("dmpc.dt", dt, 0.0, what="a finite period", unit="s")
        for name, t in (("t_b", t_b), ("t_s", t_s), ("t_t", t_t)):
            check_real(f"dmpc.{name}", t, 0.0, what="a finite horizon", unit="s")
        n_b, n_s, n_t = (max(1, round(t / dt)) for t in (t_b, t_s, t_t))
        return cls(dt=dt, n_preview=max(n_b, n_s), n_b=n_b, n_s=n_s, n_t=n_t, **kw)


def blocks_for(cfg: DMPCConfig, k):
    """Metric blocks that ``k`` iterations occupy (numpy, elementwise): one more at each start
    of ``cfg.metric_first_blocks`` below ``k``, then one more every ``metric_period``."""
    starts, p = np.asarray(cfg.metric_blocks_start), cfg.metric_period
    k = np.asarray(k)
    head = np.searchsorted(starts[:-1], k, side="left")  # first blocks begun before k
    return np.where(k <= starts[-1], head, len(starts) - 1 + -(-(k - starts[-1]) // p))


def block_end(cfg: DMPCConfig, k):
    """The first block end at or after ``k`` iterations (numpy, elementwise; 0 for 0)."""
    starts, p = np.asarray(cfg.metric_blocks_start), cfg.metric_period
    b = blocks_for(cfg, k)
    n = len(starts) - 1
    return np.where(b <= n, starts[np.minimum(b, n)], starts[-1] + (b - n) * p)


def _check(ok: bool, field: str, value, allowed: str) -> None:
    if not ok:
        raise ConfigError(field, value, allowed)


class Weights(NamedTuple):
    """Traced weights and physical parameters of problems (9)-(11).

    Attributes:
      omega_b: shape=(), weight of H^b, (m^2/s^2)^-2.
      omega_s: shape=(), weight of H^s (dimensionless cost).
      omega_t: shape=(), weight of H^t.
      omega_u: shape=(), weight of H^u, per (m/s^3)^2.
      omega_v: shape=(), weight of H^v.
      Omega_z: shape=(3,), diagonal of Omega_z on (z - z_r, z' - z'_r, z'' - z''_r).
      Omega_w: shape=(3,), diagonal of Omega_w on the torso state error, per axis.
      mu: shape=(), the controller's friction estimate.
      mass: shape=(), total mass M, kg.
      inertia: shape=(2,), upper-body inertia (I_x, I_y) about the CoM, kg m^2.
      gravity: shape=(), g, m/s^2.
      rho: shape=(), augmented-Lagrangian penalty (used by ``scheme="admm"`` only).
    """

    omega_b: jnp.ndarray
    omega_s: jnp.ndarray
    omega_t: jnp.ndarray
    omega_u: jnp.ndarray
    omega_v: jnp.ndarray
    Omega_z: jnp.ndarray
    Omega_w: jnp.ndarray
    mu: jnp.ndarray
    mass: jnp.ndarray
    inertia: jnp.ndarray
    gravity: jnp.ndarray
    rho: jnp.ndarray


# The one source of the nominal weights (config.WeightsConfig takes its defaults from here).
NOMINAL_WEIGHTS = {
    "omega_b": 1.0,
    "omega_s": 0.05,
    "omega_t": 1.0,
    "omega_u": 9.62e-5,
    "omega_v": 1e-5,
    # (30, 10, 0.5): with (3, 1, 0.05) the height is so free that, from a CoM at rest 26 mm
    # off the ZMP reference, the optimum of (11a) rides the unstable mode of the ZMP dynamics
    # (first jerk of the wrong sign, CoM leaving the support within the preview) and the
    # MJX iCub fell within 1.5 s; ten times stiffer, it walks (README, "Weights").
    "Omega_z": (30.0, 10.0, 0.5),
    "Omega_w": (3.0, 1.0, 0.05),
    "mu": 0.5,
    "mass": 33.06,
    "inertia": (0.6, 0.6),
    "gravity": GRAVITY,
    "rho": 1e-4,
}


# What each weight may be: (shape, lower bound, strict bound), finite. The one statement of
# these rules: config.WeightsConfig, default_weights and validate_problem all check them.
WEIGHT_RULES: dict[str, tuple[tuple[int, ...], float, bool]] = {
    "omega_b": ((), 0.0, True),
    "omega_s": ((), 0.0, False),
    "omega_t": ((), 0.0, False),
    "omega_u": ((), 0.0, True),
    "omega_v": ((), 0.0, False),
    "Omega_z": ((3,), 0.0, False),
    "Omega_w": ((3,), 0.0, False),
    "mu": ((), 0.0, True),
    "mass": ((), 0.0, True),
    "inertia": ((2,), 0.0, False),
    "gravity": ((), 0.0, True),
    "rho": ((), 0.0, True),
}


def _weight_allowed(name: str) -> str:
    shape, low, strict = WEIGHT_RULES[name]
    what = "a finite scalar" if shape == () else "finite values"
    return f"shape {shape}: {what} {'>' if strict else '>='} {low}"


def _concrete(value) -> np.ndarray | None:
    """``value`` as a NumPy array, or None for a tracer (under ``jit`` / ``vmap``)."""
    return None if isinstance(value, jax.core.Tracer) else np.asarray(value)


def check_concrete_scalar(field: str, value, low: float, *, strict: bool = True,
                          error=ConfigError, allowed: str = "") -> None:  # fmt: skip
    """Raise ``error(field, value, ...)`` unless ``value`` is a finite scalar above ``low``
    (at or above it when not ``strict``); checked only where it is concrete (a sweep may
    trace a CoM height or gravity). ``allowed``: what the message says is allowed."""
    a = _concrete(value)
    if a is None:
        return
    # a real number only (errors.is_real: "0.8" or True would convert to one, not pass)
    v = a.item() if a.shape == () else None
    ok = is_real(v) and (v > low if strict else v >= low)
    if not ok:
        op = ">" if strict else ">="
        raise error(field, value, allowed or f"a finite scalar {op} {low:g}")


def check_weight_shape(name: str, value) -> None:
    """Raise :class:`ConfigError` unless ``value`` has weight ``name``'s shape; traceable."""
    got = jnp.shape(value)
    if got != WEIGHT_RULES[name][0]:
        raise ConfigError(f"weights.{name}", f"array of shape {got}", _weight_allowed(name))


def check_weight(name: str, value) -> None:
    """Raise :class:`ConfigError` unless ``value`` fits :data:`WEIGHT_RULES` for ``name``.

    The shape is checked always; the values only where they are concrete, so that a weight
    traced under ``jit`` / ``vmap`` (a sweep over mu) passes with its shape checked only.
    """
    check_weight_shape(name, value)
    arr = _concrete(value)
    if arr is None:
        return
    _, low, strict = WEIGHT_RULES[name]
    ok = np.all(np.isfinite(arr)) and np.all(arr > low if strict else arr >= low)
    if not ok:
        raise ConfigError(f"weights.{name}", arr.tolist(), _weight_allowed(name))


def default_weights(dtype=jnp.float32, **overrides) -> Weights:
    """The library's nominal weights (mu = 0.5 as in the paper).

    omega_u / omega_b = 1e-6 g^2 = 9.62e-5: the paper sets the jerk regularisation "to the same
    order of magnitude as in the ZMP Preview Control problem, that is 1e-6". Kajita's ratio
    R/Q = 1e-6 weighs the ZMP error in m; h^b (5) weighs it times (g + z''), about g, so the
    same ratio in h^b's units is 1e-6 g^2. The literal 1e-6 (R/Q = 1e-8 in ZMP units) makes
    the receding-horizon loop diverge within the first step, for the linear MPC as for the
    DMPC, in float64 as in float32 (measured; see BENCHMARKS.md).

    iCub values: mass 33.06 kg (the icub-models iCubGazeboV2_5 total), upper-body inertia
    0.6 kg m^2 about the CoM (about 15 kg at 0.2 m).

    Each override is checked by :func:`check_weight` after its cast to ``dtype`` (a value
    that overflows it is not finite); traced overrides get the shape check only.
    """
    base = dict(NOMINAL_WEIGHTS)
    for k in overrides:
        if k not in base:
            raise ConfigError(f"weights.{k}", overrides[k], f"one of {sorted(base)}")
    base.update(overrides)
    arrays = {k: jnp.asarray(v, dtype) for k, v in base.items()}
    for k in overrides:
        check_weight(k, arrays[k])
    return Weights(**arrays)


class PreviewProblem(NamedTuple):
    """One measured instance of problem (9) at control step k.

    Attributes:
      c0: shape=(3, 2), measured CoM horizontal (position, velocity, acceleration) x (x, y).
      z0: shape=(3,), measured CoM height (z, z', z'').
      a0: shape=(3, 2), measured torso angles (a, a', a'') x (about x, about y), rad.
      zmp_ref: shape=(N, 2), reference CoP p^r at preview steps 1..N, m.
      z_ref: shape=(N, 3), reference height state z^r at steps 1..N.
      a_ref: shape=(N, 3, 2), reference torso state a^r at steps 1..N (first n_t used).
      weights: the :class:`Weights`.
    """

    c0: jnp.ndarray
    z0: jnp.ndarray
    a0: jnp.ndarray
    zmp_ref: jnp.ndarray
    z_ref: jnp.ndarray
    a_ref: jnp.ndarray
    weights: Weights


# The shapes make_problem accepts: the measured states as they are; each reference per step,
# (N,) + that shape, or that shape alone, held over the N steps.
_STATE_LAYOUT = {
    "c0": ((3, 2), "rows pos/vel/acc, columns x/y"),
    "z0": ((3,), "height, rate, acceleration"),
    "a0": ((3, 2), "rows angle/rate/acc, columns about x/about y"),
}
_REFERENCE_LAYOUT = {
    "zmp_ref": ((2,), "columns x/y"),
    "z_ref": ((3,), "columns height/rate/acc"),
    "a_ref": ((3, 2), "per step rows angle/rate/acc, columns about x/about y"),
}


def _state(name: str, value, dtype) -> jnp.ndarray:
    shape, layout = _STATE_LAYOUT[name]
    arr = jnp.asarray(value, dtype)
    if arr.shape != shape:
        raise StateError(
            f"problem.{name}", f"array of shape {arr.shape}", f"shape {shape}: {layout}"
        )
    return arr


def _reference(name: str, value, N: int, dtype) -> jnp.ndarray:
    step, layout = _REFERENCE_LAYOUT[name]
    arr = jnp.asarray(value, dtype)
    if arr.shape not in ((N, *step), step):
        raise StateError(
            f"problem.{name}",
            f"array of shape {arr.shape}",
            f"shape {(N, *step)} (steps 1..N = {N}) or {step} (held over the N steps): {layout}",
        )
    return jnp.broadcast_to(arr, (N, *step))


def make_problem(
    config: DMPCConfig,
    c0,
    z0,
    zmp_ref,
    *,
    a0=None,
    z_ref=None,
    a_ref=None,
    weights: Weights | None = None,
    dtype=jnp.float32,
) -> PreviewProblem:
    """Assemble a :class:`PreviewProblem`, broadcasting constant references to N steps.

    Shapes (as in :class:`PreviewProblem`): ``c0`` and ``a0`` (3, 2), ``z0`` (3,); each
    reference either per step, ``zmp_ref`` (N, 2), ``z_ref`` (N, 3), ``a_ref`` (N, 3, 2), or
    one step's shape, (2,), (3,), (3, 2), held over the N steps. Nothing is reshaped: any
    other shape raises :class:`StateError` (a (2, 3) ``c0`` laid out x/y by pos/vel/acc
    would otherwise be read as nonsense), and ``weights`` fields of the wrong shape
    :class:`ConfigError`. Values are not checked here (see :func:`validate_problem`).

    ``z_ref`` defaults to holding the measured height with zero rate; ``a_ref`` to upright.
    """
    N = config.n_preview
    c0 = _state("c0", c0, dtype)
    z0 = _state("z0", z0, dtype)
    a0 = jnp.zeros((3, 2), dtype) if a0 is None else _state("a0", a0, dtype)
    zmp_ref = _reference("zmp_ref", zmp_ref, N, dtype)
    if z_ref is None:
        z_ref = jnp.stack([z0[0], jnp.zeros_like(z0[0]), jnp.zeros_like(z0[0])])
    z_ref = _reference("z_ref", z_ref, N, dtype)
    a_ref = jnp.zeros((N, 3, 2), dtype) if a_ref is None else _reference("a_ref", a_ref, N, dtype)
    if weights is None:
        weights = default_weights(dtype)
    elif not isinstance(weights, Weights):
        raise ConfigError("weights", type(weights).__name__, "a jaxdmpc.problem.Weights")
    for name in Weights._fields:
        check_weight_shape(name, getattr(weights, name))
    return PreviewProblem(c0, z0, a0, zmp_ref, z_ref, a_ref, weights)


def validate_problem(config: DMPCConfig, problem: PreviewProblem) -> None:
    """Check of one problem: shapes, finiteness and physical ranges.

    Raises :class:`StateError` / :class:`ConfigError` naming the field. The shapes are checked
    always; values only where they are concrete: under ``jit`` / ``vmap`` the traced fields
    pass with their shapes checked, and the jitted solver reports the same conditions as
    flags instead.
    """
    N = config.n_preview
    shapes = {name: shape for name, (shape, _) in _STATE_LAYOUT.items()}
    shapes |= {name: (N, *step) for name, (step, _) in _REFERENCE_LAYOUT.items()}
    for name, shape in shapes.items():
        got = jnp.shape(getattr(problem, name))
        if got != shape:
            raise StateError(f"problem.{name}", f"array of shape {got}", f"shape {shape}")
    w = problem.weights
    if not isinstance(w, Weights):
        raise ConfigError("weights", type(w).__name__, "a jaxdmpc.problem.Weights")
    for name in Weights._fields:
        check_weight_shape(name, getattr(w, name))
    for name in shapes:
        arr = _concrete(getattr(problem, name))
        if arr is not None and not np.all(np.isfinite(arr)):
            raise StateError(f"problem.{name}", arr.tolist(), "finite values (no NaN or inf)")
    for name in Weights._fields:
        check_weight(name, getattr(w, name))
    z0, g = _concrete(problem.z0), _concrete(w.gravity)
    if z0 is None or g is None:
        return
    if float(z0[0]) <= 0:
        raise StateError("problem.z0[0]", float(z0[0]), "a CoM height > 0 m")
    if float(z0[2]) <= -float(g) + config.accel_margin:
        raise StateError(
            "problem.z0[2]",
            float(z0[2]),
            f"a vertical acceleration > -g + margin = {-float(g) + config.accel_margin} "
            "(constraint (2))",
        )
