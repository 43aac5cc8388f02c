"""Scenario configuration: TOML files loaded into frozen dataclasses.

A :class:`Config` has one section per idea, each a frozen dataclass that validates itself:

==============  ==========================================================================
``[dmpc]``      :class:`jaxdmpc.problem.DMPCConfig`, the static DMPC settings
``[weights]``   :class:`WeightsConfig`, the traced weights (:class:`jaxdmpc.problem.Weights`)
``[walk]``      :class:`jaxdmpc.gait.WalkPlan`, the footstep plan
``[zmp_preview]`` :class:`ZMPPreviewConfig`, the Kajita baseline's weights and preview
``[constrained_mpc]`` :class:`jaxdmpc.baselines.constrained_mpc.ConstrainedMPCConfig`
``[scenario]``  :class:`ScenarioConfig`, CoM height, true floor friction, pushes
``[sim]``       :class:`jaxdmpc.sim.settings.SimConfig`, the MJX iCub and the loop's periods
``[wbc]``       :class:`jaxdmpc.wbc.WBCConfig`, the whole-body QP's gains, weights, solver
``[run]``       :class:`RunConfig`, plant, planners and the random seed
==============  ==========================================================================

Layers, later ones win key by key: the embedded ``jaxdmpc/configs/default.toml`` (every key
spelled out), then an optional user file (it may set only some keys), then command-line
overrides ``section.key=value`` whose value is read as a TOML value (a bare word that is not
TOML is taken as a string: ``dmpc.scheme=dual``). An array of tables such as
``[[scenario.pushes]]`` is replaced as a whole.

Every bad input raises :class:`jaxdmpc.errors.ConfigError` naming the dotted field, the
value seen and what is allowed: unknown sections or keys (listing the valid ones), wrong
types (``bool`` is not an ``int``; an ``int`` is accepted for a ``float``; floats must be
finite), and the range checks of each dataclass.

:func:`dump_toml` writes a canonical TOML text that :func:`loads_config` reads back to an
equal :class:`Config`; :func:`config_hash` hashes that text for checkpoint compatibility.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.resources
import json
import math
import os
import tomllib
import typing
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, Literal

import jax.numpy as jnp

from .baselines.constrained_mpc import ConstrainedMPCConfig
from .errors import ConfigError, check_real, is_real
from .gait import WalkPlan
from .planners import BUILTIN
from .planners import check_all as check_planners
from .problem import NOMINAL_WEIGHTS, WEIGHT_RULES, DMPCConfig, Weights, default_weights
from .sim.settings import SimConfig
from .wbc import WBCConfig

PLANNERS = BUILTIN
"""The built-in planner names; ``run.planners`` also takes the names and import specs of
:mod:`jaxdmpc.planners` (a planner of your own)."""
DEFAULT_PLANNERS = ("dmpc", "zmp_preview", "linear_mpc")
"""``run.planners`` by default: the DMPC and the paper's baselines (the constrained MPC,
not in the paper's comparison, is one more rollout of the quickstart's minutes on a CPU)."""

_DEFAULT_RESOURCE = "configs/default.toml"


def _reals(field: str, value: Any, n: int, *, low: float, strict: bool) -> tuple[float, ...]:
    ok = isinstance(value, tuple | list) and len(value) == n
    ok = ok and all(is_real(v) for v in value)
    ok = ok and all(v > low if strict else v >= low for v in value)
    if not ok:
        rel = ">" if strict else ">="
        raise ConfigError(field, value, f"an array of {n} finite real numbers {rel} {low}")
    return tuple(value)


@dataclasses.dataclass(frozen=True)
class WeightsConfig:
    """The traced weights of problems (9)-(11); see :class:`jaxdmpc.problem.Weights`.

    Defaults are those of :func:`jaxdmpc.problem.default_weights`. Units: ``mass`` kg,
    ``inertia`` (I_x, I_y) kg m^2 about the CoM, ``gravity`` m/s^2; ``mu`` is the
    controller's friction estimate (the true floor friction is ``scenario.mu``).
    """

    omega_b: float = NOMINAL_WEIGHTS["omega_b"]
    omega_s: float = NOMINAL_WEIGHTS["omega_s"]
    omega_t: float = NOMINAL_WEIGHTS["omega_t"]
    omega_u: float = NOMINAL_WEIGHTS["omega_u"]
    omega_v: float = NOMINAL_WEIGHTS["omega_v"]
    Omega_z: tuple[float, float, float] = NOMINAL_WEIGHTS["Omega_z"]
    Omega_w: tuple[float, float, float] = NOMINAL_WEIGHTS["Omega_w"]
    mu: float = NOMINAL_WEIGHTS["mu"]
    mass: float = NOMINAL_WEIGHTS["mass"]
    inertia: tuple[float, float] = NOMINAL_WEIGHTS["inertia"]
    gravity: float = NOMINAL_WEIGHTS["gravity"]
    rho: float = NOMINAL_WEIGHTS["rho"]

    def __post_init__(self):
        # The ranges are jaxdmpc.problem.WEIGHT_RULES, shared with default_weights.
        for f, (shape, low, strict) in WEIGHT_RULES.items():
            if shape == ():
                check_real(f"weights.{f}", getattr(self, f), low, low_open=strict)
            else:
                v = _reals(f"weights.{f}", getattr(self, f), shape[0], low=low, strict=strict)
                object.__setattr__(self, f, v)

    def to_weights(self, dtype=jnp.float32) -> Weights:
        """The :class:`jaxdmpc.problem.Weights` arrays, of ``dtype``."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return default_weights(dtype, **fields)


@dataclasses.dataclass(frozen=True)
class ZMPPreviewConfig:
    """Weights of the ZMP preview baseline (Z2) and its preview span.

    Attributes:
      q_e: weight on the ZMP error, per m^2.
      r: weight on the jerk increment, per (m/s^3)^2.
      preview: preview span N_L * dt, s (at least one sample of ``dmpc.dt``).
    """

    q_e: float = 1.0
    r: float = 1e-6
    preview: float = 1.0

    def __post_init__(self):
        for f in ("q_e", "r", "preview"):
            check_real(f"zmp_preview.{f}", getattr(self, f), 0.0)

    def n_preview(self, dt: float) -> int:
        """N_L, the preview length in samples of period ``dt`` (s): round(preview / dt)."""
        check_real("zmp_preview.dt", dt, 0.0)
        return max(1, round(self.preview / dt))


@dataclasses.dataclass(frozen=True)
class Push:
    """A constant external force on the waist over ``[t, t + duration)``.

    In the MJX plant it acts at the waist body's centre of mass (``xfrc_applied`` of
    ``root_link``; :mod:`jaxdmpc.sim.icub`), as the paper pushes its iCub; the reduced plant
    of :mod:`jaxdmpc.reduced_sim` has only the CoM to push.

    Attributes:
      t: start time, s (>= 0).
      duration: s (> 0).
      force: (F_x, F_y, F_z) in the world frame, N (scaled by ``scenario.push_amplitude``).
    """

    t: float
    duration: float
    force: tuple[float, float, float]

    _ERROR_PREFIX: ClassVar[str] = "push"

    def __post_init__(self):
        check_real("push.t", self.t, 0.0, low_open=False)
        check_real("push.duration", self.duration, 0.0)
        force = self.force
        ok = isinstance(force, tuple | list) and len(force) == 3
        ok = ok and all(is_real(v) for v in force)
        if not ok:
            raise ConfigError("push.force", force, "an array of 3 finite forces (N)")
        object.__setattr__(self, "force", tuple(force))


def _fig9_pushes() -> tuple[Push, ...]:
    # The paper's Fig. 9: a lateral push, then a forward one.
    return (
        Push(t=2.0, duration=0.1, force=(0.0, 40.0, 0.0)),
        Push(t=3.0, duration=0.1, force=(40.0, 0.0, 0.0)),
    )


@dataclasses.dataclass(frozen=True)
class ScenarioConfig:
    """The simulated world.

    Attributes:
      duration: simulated span, s; 0 means the walk's duration (``WalkPlan.duration``).
      com_height: nominal CoM height z_c, m (> 0).
      mu: the true floor friction coefficient (> 0); the controller's estimate is
        ``weights.mu``.
      push_amplitude: factor on every push force (>= 0; 0 switches pushes off).
      pushes: the :class:`Push` profile.
    """

    duration: float = 0.0
    com_height: float = 0.53
    mu: float = 0.5
    push_amplitude: float = 1.0
    pushes: tuple[Push, ...] = dataclasses.field(default_factory=_fig9_pushes)

    def __post_init__(self):
        check_real("scenario.duration", self.duration, 0.0, low_open=False)
        check_real("scenario.com_height", self.com_height, 0.0)
        check_real("scenario.mu", self.mu, 0.0)
        check_real("scenario.push_amplitude", self.push_amplitude, 0.0, low_open=False)
        pushes = self.pushes
        if not (isinstance(pushes, tuple | list) and all(isinstance(p, Push) for p in pushes)):
            raise ConfigError("scenario.pushes", pushes, "an array of Push tables")
        object.__setattr__(self, "pushes", tuple(pushes))

    def resolved_duration(self, walk: WalkPlan) -> float:
        """The simulated span, s: ``duration``, or ``walk.duration`` when it is 0."""
        return self.duration if self.duration > 0 else walk.duration


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """What a run does.

    Attributes:
      plant: ``"mjx"``, the iCub in MJX under the whole-body controller
        (:mod:`jaxdmpc.sim.closed_loop`), or ``"reduced"``, each planner driving its own
        previewed dynamics (:mod:`jaxdmpc.reduced_sim`).
      planners: the planners to run, without repeats: each one of :data:`PLANNERS`, a name
        given to :func:`jaxdmpc.planners.register` or an import spec
        ``"package.module:NAME"`` / ``"path/to/file.py:NAME"`` of a
        :class:`jaxdmpc.planners.Planner` (imported when the config is built).
      seed: seed of the run's ``jax.random`` key (integer >= 0).
    """

    plant: Literal["mjx", "reduced"] = "mjx"
    planners: tuple[str, ...] = DEFAULT_PLANNERS
    seed: int = 0

    def __post_init__(self):
        if self.plant not in ("mjx", "reduced"):
            raise ConfigError("run.plant", self.plant, "one of ['mjx', 'reduced']")
        p = self.planners
        if not (isinstance(p, tuple | list) and len(p) >= 1):
            raise ConfigError("run.planners", p, "a non-empty array of planners without repeats")
        check_planners("run.planners", p)
        object.__setattr__(self, "planners", tuple(p))
        s = self.seed
        if not (isinstance(s, int) and not isinstance(s, bool) and s >= 0):
            raise ConfigError("run.seed", s, "an integer >= 0")


@dataclasses.dataclass(frozen=True)
class Config:
    """The whole scenario; sections as in the module docstring."""

    dmpc: DMPCConfig = dataclasses.field(default_factory=DMPCConfig)
    weights: WeightsConfig = dataclasses.field(default_factory=WeightsConfig)
    walk: WalkPlan = dataclasses.field(default_factory=WalkPlan)
    zmp_preview: ZMPPreviewConfig = dataclasses.field(default_factory=ZMPPreviewConfig)
    constrained_mpc: ConstrainedMPCConfig = dataclasses.field(default_factory=ConstrainedMPCConfig)
    scenario: ScenarioConfig = dataclasses.field(default_factory=ScenarioConfig)
    sim: SimConfig = dataclasses.field(default_factory=SimConfig)
    wbc: WBCConfig = dataclasses.field(default_factory=WBCConfig)
    run: RunConfig = dataclasses.field(default_factory=RunConfig)

    def __post_init__(self):
        for name, tp in typing.get_type_hints(type(self)).items():
            v = getattr(self, name)
            if not isinstance(v, tp):
                raise ConfigError(name, v, f"a {tp.__name__}")
        dt = self.dmpc.dt
        if self.zmp_preview.preview < dt:
            raise ConfigError(
                "zmp_preview.preview",
                self.zmp_preview.preview,
                f"a span >= dmpc.dt = {dt} s (at least one preview sample)",
            )
        # A push that starts after the run ends would never act, silently.
        end = self.scenario.resolved_duration(self.walk)
        if self.scenario.push_amplitude > 0:
            for i, push in enumerate(self.scenario.pushes):
                if push.t >= end:
                    raise ConfigError(
                        f"scenario.pushes[{i}].t", push.t,
                        f"a start time < the run's duration, {end:g} s (scenario.duration, "
                        "or the walk's when it is 0)",
                    )  # fmt: skip


# --- reading -----------------------------------------------------------------------------


def _describe(tp: Any) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is float:
        return "a finite float (an integer is accepted)"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "a boolean (true or false)"
    if tp is str:
        return "a string"
    if origin is Literal:
        return f"one of {list(args)}"
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"an array of {_plural(args[0])}"
        return f"an array of {len(args)} {_plural(args[0])}"
    if dataclasses.is_dataclass(tp):
        return f"a table with keys {[f.name for f in dataclasses.fields(tp)]}"
    return repr(tp)


def _plural(tp: Any) -> str:
    if dataclasses.is_dataclass(tp):
        return f"tables with keys {[f.name for f in dataclasses.fields(tp)]}"
    return {float: "floats", int: "integers", str: "strings", bool: "booleans"}.get(tp, str(tp))


def _scalar(field: str, value: Any, tp: Any) -> Any:
    """``value`` checked against a scalar type; ``_BAD`` if it does not fit."""
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            if math.isfinite(value):
                return float(value)
        return _BAD
    if tp is int:
        return value if isinstance(value, int) and not isinstance(value, bool) else _BAD
    if tp is bool:
        return value if isinstance(value, bool) else _BAD
    if tp is str:
        return value if isinstance(value, str) else _BAD
    if typing.get_origin(tp) is Literal:
        return value if isinstance(value, str) and value in typing.get_args(tp) else _BAD
    raise TypeError(f"{field}: unsupported config type {tp!r}")


_BAD = object()


def _convert(field: str, value: Any, tp: Any) -> Any:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, field)
    if origin is tuple:
        variadic = len(args) == 2 and args[1] is Ellipsis
        if not isinstance(value, list | tuple) or (not variadic and len(value) != len(args)):
            raise ConfigError(field, value, _describe(tp))
        elems = [args[0]] * len(value) if variadic else list(args)
        if dataclasses.is_dataclass(args[0]):
            return tuple(
                _convert(f"{field}[{i}]", v, t)
                for i, (v, t) in enumerate(zip(value, elems, strict=True))
            )
        out = tuple(_scalar(field, v, t) for v, t in zip(value, elems, strict=True))
        if any(v is _BAD for v in out):
            raise ConfigError(field, value, _describe(tp))
        return out
    out = _scalar(field, value, tp)
    if out is _BAD:
        raise ConfigError(field, value, _describe(tp))
    return out


def _build(cls: type, data: Any, prefix: str) -> Any:
    """An instance of dataclass ``cls`` from the table ``data``; fields named ``prefix.key``."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    name = (lambda k: f"{prefix}.{k}") if prefix else (lambda k: k)
    if not isinstance(data, Mapping):
        raise ConfigError(prefix or "config", data, _describe(cls))
    for key in data:
        if key not in fields:
            raise ConfigError(name(key), data[key], f"one of {list(fields)}")
    hints = typing.get_type_hints(cls)
    kwargs = {k: _convert(name(k), v, hints[k]) for k, v in data.items()}
    for f in fields.values():
        missing = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if missing and f.name not in kwargs:
            raise ConfigError(name(f.name), None, f"a required key: {_describe(hints[f.name])}")
    try:
        return cls(**kwargs)
    except ConfigError as e:
        own = getattr(cls, "_ERROR_PREFIX", None)
        if own and prefix and e.field.startswith(own + "."):
            field = prefix + e.field[len(own) :]
            raise ConfigError(field, e.value, e.allowed) from e
        raise


def config_from_dict(data: Mapping[str, Any]) -> Config:
    """Validate a nested mapping (sections of keys) into a :class:`Config`.

    Missing sections and keys take the dataclass defaults (which equal the embedded
    default file).
    """
    return _build(Config, data, "")


def _merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in base.items()}
    for k, v in top.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k].update(v)
        else:
            out[k] = v
    return out


def _parse_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(source, str(e), "valid TOML") from e


def parse_override(text: str) -> tuple[str, str, Any]:
    """``"section.key=value"`` -> ``(section, key, value)``, the value read as TOML.

    A value that is not valid TOML is taken as a string (``dmpc.scheme=dual``).
    """
    allowed = "'section.key=value', e.g. 'dmpc.n_s=12' or 'run.planners=[\"dmpc\"]'"
    if not isinstance(text, str) or "=" not in text:
        raise ConfigError("--set", text, allowed)
    key, raw = (s.strip() for s in text.split("=", 1))
    parts = key.split(".")
    if len(parts) != 2 or not all(parts):
        raise ConfigError("--set", text, allowed)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return parts[0], parts[1], value


def default_toml() -> str:
    """The text of the embedded ``jaxdmpc/configs/default.toml``."""
    return importlib.resources.files("jaxdmpc").joinpath(_DEFAULT_RESOURCE).read_text("utf-8")


def loads_config(
    text: str | None = None, overrides: Sequence[str] = (), *, source: str = "config"
) -> Config:
    """Like :func:`load_config`, from TOML ``text`` (None: the embedded default only).

    ``source`` names the text in a TOML syntax error.
    """
    data = _parse_toml(default_toml(), f"jaxdmpc/{_DEFAULT_RESOURCE}")
    if text is not None:
        data = _merge(data, _parse_toml(text, source))
    if isinstance(overrides, str):
        overrides = (overrides,)
    for item in overrides:
        section, key, value = parse_override(item)
        data = _merge(data, {section: {key: value}})
    return config_from_dict(data)


def load_config(
    path: str | os.PathLike[str] | None = None, overrides: Sequence[str] = ()
) -> Config:
    """Load a :class:`Config`: the embedded default, then the file at ``path``, then overrides.

    Args:
      path: a TOML file setting any subset of the keys; None for the embedded default.
      overrides: ``"section.key=value"`` strings (``--set`` on the command line).

    Raises:
      ConfigError: an unreadable file, bad TOML, a malformed override (field ``"--set"``),
        an unknown section or key, a wrong type, or an out-of-range value.
    """
    text = None
    if path is not None:
        try:
            with open(path, "rb") as fh:
                text = fh.read().decode("utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise ConfigError("config", os.fspath(path), f"a readable UTF-8 TOML file ({e})") from e
    return loads_config(text, overrides, source=os.fspath(path) if path is not None else "config")


# --- writing -----------------------------------------------------------------------------


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """``cfg`` as nested dicts of plain values (tuples become lists), as TOML would read it."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        return v

    return plain(cfg)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest text that reads back to the same double
    if isinstance(v, str):
        return json.dumps(v)  # JSON string escapes are valid TOML basic-string escapes
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and len(v) > 0 and all(isinstance(x, Mapping) for x in v)


def dump_toml(cfg: Config) -> str:
    """Canonical TOML text of ``cfg`` (fixed key order, no comments).

    ``loads_config(dump_toml(cfg)) == cfg``.
    """
    lines: list[str] = []
    for section, table in config_to_dict(cfg).items():
        lines.append(f"[{section}]")
        arrays = {k: v for k, v in table.items() if _is_table_array(v)}
        for k, v in table.items():
            if k not in arrays:
                lines.append(f"{k} = {_toml_value(v)}")
        for k, rows in arrays.items():
            for row in rows:
                lines.append("")
                lines.append(f"[[{section}.{k}]]")
                lines.extend(f"{rk} = {_toml_value(rv)}" for rk, rv in row.items())
        lines.append("")
    return "\n".join(lines)


def config_hash(cfg: Config) -> str:
    """First 16 hex digits of the sha256 of :func:`dump_toml` (checkpoint compatibility)."""
    return hashlib.sha256(dump_toml(cfg).encode("utf-8")).hexdigest()[:16]
