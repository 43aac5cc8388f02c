r"""Your own planner in the loops, the sweeps and the reports: the plug-in interface.

The built-in planners (:data:`BUILTIN`: the DMPC and the baselines) are selected by name. Any
other balance controller that plans CoM (and optionally height and torso) jerks from the
measured state and the ZMP reference can take their place everywhere a planner name is read
(``run.planners``, a sweep's ``planners`` or ``axes.planner``, :func:`jaxdmpc.reduced_sim.
rollout`, :func:`jaxdmpc.sim.closed_loop.rollout`, ``jaxdmpc bench rollout --planner``), so
that it is pushed, swept over mu, scored with the same metrics and timed like the DMPC.
Give it as

* a name registered with :func:`register` (from Python, before the run), or
* an import spec ``"package.module:NAME"`` (a module Python can import: on ``sys.path``, which
  the ``jaxdmpc`` command does not extend by the working directory) or
  ``"path/to/file.py:NAME"`` (a path relative to the working directory), whose ``NAME`` is a
  :class:`Planner`; a TOML file can name it. Each file or module is imported once.

A :class:`Planner` is two pure JAX functions (jit, vmap and scan are applied around them):

* ``init(ctx, inp) -> state``: the planner's carried state (any pytree) before the first call;
* ``step(ctx, state, inp) -> (state, Command)``: one planner call.

``ctx`` is a :class:`Context` of static settings (the preview grid, the call period, the
nominal height); ``inp`` a :class:`PlannerInput` of traced arrays (the measured CoM, height
and torso states, the ZMP reference and the planned support over the preview, the weights
with the friction estimate). The :class:`Command` holds the jerks held over the next period.

What the loop does with it is what it does with the built-in baselines:

* the horizontal jerk ``u`` drives the CoM reference; the height (``v``) and torso (``w``)
  jerks are used only when the planner declares ``height=True`` / ``torso=True``; otherwise the
  height is held at ``z_ref`` by the loop's height PD and the torso is left to the posture
  task, as for ZMP preview control and the linear MPC;
* a non-finite command (of what is applied: ``v`` and ``w`` only where planned) or carried
  state is never applied: the previous carried state is kept, the call is flagged
  (``flags[2]``, "nonfinite", and ``flags[0]`` cleared; on the reduced model zero jerks are
  applied, in the MJX closed loop the reference holds the current position at rest and
  ``plans.failed`` is set), as for the built-in baselines;
* ``Command.iterations`` and ``Command.converged`` fill the rollout's per-call iteration count
  and ``flags[0]``, so a sweep reports unconverged calls of an iterative planner too.

The rest of a rollout's flags (the DMPC's cone and line-search flags) stay False.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import os
import sys
from collections.abc import Callable
from typing import Any, NamedTuple

from .errors import ConfigError

BUILTIN = ("dmpc", "zmp_preview", "linear_mpc", "constrained_mpc")
"""The planners implemented in jaxdmpc (:mod:`jaxdmpc.dual_decomposition` and
:mod:`jaxdmpc.baselines`), chosen by these names."""


class Context(NamedTuple):
    """Static settings of the loop a planner runs in (Python numbers).

    Attributes:
      dt: step of the preview grid of :attr:`PlannerInput.zmp_ref`, s (``dmpc.dt``).
      n_preview: samples of that grid (``dmpc.n_preview``).
      period: time between two planner calls, s: ``dmpc.dt`` on the reduced model,
        ``sim.planner_period`` in the MJX closed loop. The command's jerks are held for it.
      z_ref: nominal CoM height, m.
      plant: ``"reduced"`` or ``"mjx"``.
    """

    dt: float
    n_preview: int
    period: float
    z_ref: float
    plant: str


class PlannerInput(NamedTuple):
    """What a planner sees at one call (traced arrays, float32 in the loops).

    Attributes:
      c: shape=(3, 2), the CoM's horizontal state, rows position, velocity, acceleration
        (x, y columns), m, m/s, m/s^2, as the DMPC gets it. In the MJX closed loop: measured
        position and velocity, the acceleration the running plan's (a 2 ms contact
        simulation's is noise); on the reduced model: the plant's, the push's acceleration
        included.
      z: shape=(3,), the CoM height's state, likewise.
      a: shape=(3, 2), the torso's roll/pitch state (rad, rad/s, rad/s^2).
      zmp_ref: shape=(n_preview, 2), the ZMP reference at the next ``n_preview`` samples of
        the ``dt`` grid, m.
      support_a, support_d: shape=(n_preview, 2) each, the planned support at those samples
        as segments from ``a`` to ``d`` (:func:`jaxdmpc.support.segments`): the foot's
        centre in single support, the two feet's in double support; None on the reduced
        model when the caller passed no support.
      weights: the :class:`jaxdmpc.problem.Weights` (mass, gravity, the friction estimate
        ``mu``, the DMPC's weights), traced: vmapped over in sweeps of mu.
      k: shape=(), int32, index of this call (time ``k * ctx.period``).
    """

    c: Any
    z: Any
    a: Any
    zmp_ref: Any
    support_a: Any
    support_d: Any
    weights: Any
    k: Any


class Command(NamedTuple):
    """A planner's output for the next period.

    Attributes:
      u: shape=(2,), horizontal CoM jerk, m/s^3.
      v: shape=(), vertical CoM jerk, m/s^3 (read when ``Planner.height``; else may be None).
      w: shape=(2,), torso roll/pitch jerk, rad/s^3 (read when ``Planner.torso``; else None).
      iterations: shape=(), int, iterations of an iterative planner (None: 0).
      converged: shape=(), bool (None: True). The metrics count a call as not converged
        where ``iterations > 0`` and not ``converged``, as for the built-ins (whose
        non-iterative baselines report 0 iterations): an iterative planner reports both.
    """

    u: Any
    v: Any = None
    w: Any = None
    iterations: Any = None
    converged: Any = None


@dataclasses.dataclass(frozen=True)
class Planner:
    """A balance planner the loops can run (see the module docstring).

    Attributes:
      init: ``(ctx, inp) -> state``, the carried state before the first call (any pytree of
        arrays of fixed shapes; ``()`` for none).
      step: ``(ctx, state, inp) -> (state, Command)``, one call; pure JAX.
      height: the planner plans the CoM height (``Command.v`` is tracked, with the DMPC's
        gains); False: the height PD holds ``z_ref``.
      torso: the planner plans the torso (``Command.w`` is tracked as the DMPC's torso is);
        False: no torso task beyond the posture.
      label: the name the legends of the main job's rollout figures give it (default: its
        spec or name; tables, reports and sweep figures use the spec or name).
    """

    init: Callable[[Context, PlannerInput], Any]
    step: Callable[[Context, Any, PlannerInput], tuple[Any, Command]]
    height: bool = False
    torso: bool = False
    label: str = ""

    def __post_init__(self):
        for f in ("init", "step"):
            if not callable(getattr(self, f)):
                raise ConfigError(f"Planner.{f}", getattr(self, f), "a callable")
        for f in ("height", "torso"):
            if not isinstance(getattr(self, f), bool):
                raise ConfigError(f"Planner.{f}", getattr(self, f), "True or False")
        if not isinstance(self.label, str):
            raise ConfigError("Planner.label", self.label, "a string")


_REGISTRY: dict[str, Planner] = {}
_SPECS: dict[str, Planner] = {}


def register(name: str, planner: Planner) -> None:
    """Make ``planner`` selectable as ``name`` in this process (configs, sweeps, rollouts).

    Raises ConfigError for a name of :data:`BUILTIN`, a name with ``:`` (an import spec), a
    name already registered to another planner, or a ``planner`` that is not a Planner."""
    if not isinstance(name, str) or not name or ":" in name or name in BUILTIN:
        raise ConfigError(
            "planner name", name, f"a non-empty string without ':', none of {list(BUILTIN)}"
        )
    if not isinstance(planner, Planner):
        raise ConfigError(f"planner {name!r}", planner, "a jaxdmpc.planners.Planner")
    if _REGISTRY.get(name, planner) is not planner:
        raise ConfigError("planner name", name, "a name not registered to another planner")
    _REGISTRY[name] = planner


def unregister(name: str) -> None:
    """Forget a name given to :func:`register` (no error if unknown)."""
    _REGISTRY.pop(name, None)


def _load_spec(field: str, spec: str) -> Planner:
    where, _, attr = spec.rpartition(":")
    if not where or not attr.isidentifier():
        raise ConfigError(field, spec, _ALLOWED)
    if where.endswith(".py"):
        path = os.path.abspath(where)
        if not os.path.isfile(path):
            raise ConfigError(field, spec, f"{_ALLOWED}; there is no file {path}")
        mod_name = "jaxdmpc_user_planner_" + hashlib.sha1(path.encode()).hexdigest()[:12]
        module = sys.modules.get(mod_name)
        if module is None:
            loader = importlib.util.spec_from_file_location(mod_name, path)
            module = importlib.util.module_from_spec(loader)
            # registered before it runs, as an import does: a dataclass of a module with
            # postponed annotations looks its module up while the module runs
            sys.modules[mod_name] = module
            try:
                loader.loader.exec_module(module)
            except Exception as e:
                del sys.modules[mod_name]
                raise ConfigError(field, spec, f"{_ALLOWED}; importing it raised {e!r}") from e
    else:
        try:
            module = importlib.import_module(where)
        except Exception as e:
            raise ConfigError(field, spec, f"{_ALLOWED}; importing it raised {e!r}") from e
    if not hasattr(module, attr):
        raise ConfigError(field, spec, f"{_ALLOWED}; {where} has no attribute {attr!r}")
    planner = getattr(module, attr)
    if not isinstance(planner, Planner):
        raise ConfigError(
            field, spec, f"{_ALLOWED}; {attr} is a {type(planner).__name__}, not a Planner"
        )
    return planner


_ALLOWED = (
    f"one of {list(BUILTIN)}, a name given to jaxdmpc.planners.register, or an import spec "
    "'package.module:NAME' / 'path/to/file.py:NAME' of a jaxdmpc.planners.Planner"
)


def check(field: str, name: Any) -> str:
    """``name`` if it selects a planner (importing an import spec once); else ConfigError
    naming ``field``."""
    if not isinstance(name, str):
        raise ConfigError(field, name, _ALLOWED)
    if name in BUILTIN or name in _REGISTRY:
        return name
    if ":" not in name:
        raise ConfigError(field, name, _ALLOWED)
    key = _spec_key(name)
    if key not in _SPECS:
        _SPECS[key] = _load_spec(field, name)
    return name


def _spec_key(spec: str) -> str:
    """An import spec with a file path made absolute (relative paths are read from the
    working directory): two spellings of one file share one import, and a relative spec
    after a change of directory is the other file's."""
    where, _, attr = spec.rpartition(":")
    return f"{os.path.abspath(where)}:{attr}" if where.endswith(".py") else spec


def get(name: str, field: str = "planner") -> str | Planner:
    """The name itself for a built-in planner, else the :class:`Planner` it selects."""
    check(field, name)
    if name in BUILTIN:
        return name
    return _REGISTRY[name] if name in _REGISTRY else _SPECS[_spec_key(name)]


def check_all(field: str, names) -> tuple:
    """``names`` (a sequence of planner names) checked one by one (``field[i]``) and for
    repeats: two names of one planner (``p.py:P`` and ``./p.py:P``, or a registered name and
    a spec of the same object) would run it twice."""
    names = tuple(names)
    seen = {}
    for i, n in enumerate(names):
        p = get(n, f"{field}[{i}]")
        ident = p if isinstance(p, str) else id(p)
        if ident in seen:
            same = "listed twice" if names[seen[ident]] == n else (
                f"the same planner as {names[seen[ident]]!r}"
            )  # fmt: skip
            raise ConfigError(field, n, f"planners without repeats: {n!r} is {same}")
        seen[ident] = i
    return names


def label(name: str) -> str:
    """A custom planner's label (its ``Planner.label`` or its name); a built-in's name."""
    p = get(name)
    return name if isinstance(p, str) else (p.label or name)


def command_arrays(cmd: Command, dtype):
    """(u (2,), v (), w (2,), iterations int32, converged bool) with the Command's defaults
    filled in and the shapes checked (a mis-shaped command is a trace-time error naming the
    field)."""
    import jax.numpy as jnp

    if not isinstance(cmd, Command):
        raise ConfigError("Planner.step output[1]", type(cmd).__name__, "a Command")
    u = jnp.asarray(cmd.u, dtype)
    v = jnp.zeros((), dtype) if cmd.v is None else jnp.asarray(cmd.v, dtype)
    w = jnp.zeros((2,), dtype) if cmd.w is None else jnp.asarray(cmd.w, dtype)
    it = jnp.int32(0) if cmd.iterations is None else jnp.asarray(cmd.iterations, jnp.int32)
    conv = jnp.bool_(True) if cmd.converged is None else jnp.asarray(cmd.converged, bool)
    for f, x, shape in (("u", u, (2,)), ("v", v, ()), ("w", w, (2,)),
                        ("iterations", it, ()), ("converged", conv, ())):  # fmt: skip
        if x.shape != shape:
            raise ConfigError(f"Command.{f}", f"shape {x.shape}", f"shape {shape}")
    return u, v, w, it, conv


def file_stem(name: str) -> str:
    """``name`` made safe for a file name: itself where it is (the built-ins), else with
    ``_`` for each other character (an import spec holds ``/`` and ``:``) and 8 hex digits of
    its hash, so that two specs never share a file."""
    safe = "".join(ch if ch.isalnum() or ch in "_.-" else "_" for ch in name)
    if safe == name:
        return name
    return f"{safe}_{hashlib.sha1(name.encode()).hexdigest()[:8]}"


def source_digest(name: str) -> str | None:
    """SHA-256 (first 16 hex digits) of the source file of a custom planner's ``step`` (and
    ``init``, where another file), for a sweep's checkpoints: a resume after the planner's code
    changed would mix two planners in one table. None for a built-in, or where Python cannot
    tell the file (a planner defined in an interactive session)."""
    import inspect

    p = get(name)
    if isinstance(p, str):
        return None
    h = hashlib.sha256()
    files = []
    for fn in (p.step, p.init):
        try:
            path = inspect.getsourcefile(fn)
        except TypeError:  # a builtin or C function
            path = None
        if path is None or not os.path.isfile(path):
            return None
        if path not in files:
            files.append(path)
    for path in files:
        with open(path, "rb") as f:
            h.update(f.read())
    return h.hexdigest()[:16]
