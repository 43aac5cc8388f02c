"""Robustness sweeps: grids over friction, pushes and horizons of the MJX pushed walk.

A sweep file (TOML, ``configs/sweeps/``) has two tables::

    [sweep]
    name = "paper_mu_push"
    base = ""                       # scenario config (path relative to this file; "" = default)
    planners = ["dmpc", "zmp_preview"]
    chunk = 0                       # rollouts per device and chunk; 0 = automatic
    set = ["scenario.duration=4.0"] # overrides of the base scenario, as --set

    [axes]
    mu = {start = 0.15, stop = 0.6, num = 10}        # a range
    push_amplitude = [0.0, 1.0, 2.0]                  # a list
    push_direction = {distribution = "uniform", low = 0.0, high = 360.0, samples = 4}

Axes (``AXES``): array axes are ``vmap``-ed inside one compiled rollout, the true floor
friction ``mu``, the controller's estimate ``mu_hat``, ``push_amplitude`` (factor on every
push), ``push_direction`` (deg, rotates every push's horizontal force), ``push_time`` (s,
added to every push's start), ``push_jitter`` (a relative change of every push's force, at
most :data:`JITTER_MAX` in size: replicates of one walk a hair apart, whose spread of mu_min,
``summary.json``'s ``mu_min_spread``, is the error bar of the grid's mu_min: a walk on the
edge of sliding flips with float-level changes; a replicate is the walk of push amplitude
``a * (1 + j)``, ``jaxdmpc run --set scenario.push_amplitude=...`` reruns one); static
axes form groups that each compile once: ``planner`` (a built-in or a planner of your own,
:mod:`jaxdmpc.planners`) and the horizons ``n_b``, ``n_s``, ``n_t`` (steps; max(n_b, n_s) of
every group must be the base's
``dmpc.n_preview``, the schedule's preview length, checked when the file is read). The
grid is the Cartesian product of all axes; a random axis contributes its ``samples`` draws
(``numpy.random.default_rng(run.seed)``: other draws come from another ``run.seed``, more
from more ``samples``; the rollouts themselves are deterministic, so there is no seed axis).
Refused, since they would only repeat rollouts: a value listed twice, a horizon axis without
the DMPC among the planners, a push axis whose every push amplitude is 0. With the DMPC and a
baseline, a horizon axis multiplies the DMPC's rollouts only, and a walk of push amplitude 0
comes once whatever the push direction, time and jitter axes (:func:`grid`: None in those columns).
A random axis's ``low`` and ``high`` are checked against the axis's range, not only its draws.

Execution (:func:`run_sweep`): per group, chunks of rollouts split over every local device
(each device running the same single-device program on its slice; with an explicit
``chunk``, the same number of rollouts per device whatever the device count, so that results
do not depend on it; a resumed sweep keeps the rollouts per device of its checkpoint;
inside a device, ``rollout_batch``: one ``vmap`` on accelerators, environments one by one on
the CPU). Under ``jax.distributed`` (several hosts, one process each) the chunk is split over
the devices of every process, and the metrics are gathered (:class:`_Hosts`). After every
chunk the metrics of all rollouts done so far are checkpointed with orbax
(``DIR/checkpoints``), with the sweep's canonical text, a SHA-256 of the results and what
the numbers depend on besides the file (:func:`environment`: float32 product precision,
backend, device kind, versions): ``--resume`` continues from the last complete chunk (a chunk
killed midway is recomputed, so a resumed sweep equals an uninterrupted one), refuses a
checkpoint of another sweep (saying which keys differ), of another precision or backend
(:data:`ENV_REFUSED`; another device kind or version: a warning), of other library code
(:func:`library_digest`) or of a custom planner whose source file has changed
(:func:`jaxdmpc.planners.source_digest`), and skips a corrupt or
partial checkpoint for the newest usable one, with a warning. Results: ``DIR/results.csv`` (one row
per rollout, every parameter and metric; ``results.parquet`` too if pyarrow is importable),
``summary.json``, figures and ``report.md`` (:mod:`jaxdmpc.sweep_report`).
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import functools
import hashlib
import itertools
import json
import math
import os
import re
import time
import tomllib
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from . import planners
from .config import PLANNERS, Config, dump_toml, load_config
from .errors import ConfigError, JaxdmpcError, check_real, is_real
from .metrics import closed_loop_metrics

ARRAY_AXES = ("mu", "mu_hat", "push_amplitude", "push_direction", "push_time", "push_jitter")
# The largest |push_jitter|: a relative change of the push to probe how sensitive a walk on
# the edge of sliding is (two float-level program changes flipped 4 of 42 walks of
# paper_mu_push_cpu at mu 0.30-0.35, 2026-12-21), not another push: push_amplitude is that.
JITTER_MAX = 0.01
# not read by a walk of push amplitude 0
PUSH_SHAPE_AXES = ("push_direction", "push_time", "push_jitter")
HORIZON_AXES = ("n_b", "n_s", "n_t")  # the DMPC's; the baselines do not read them
STATIC_AXES = ("planner", *HORIZON_AXES)
AXES = STATIC_AXES + ARRAY_AXES
NAME_RE = re.compile(r"[A-Za-z0-9_.-]+")  # sweep.name
# m: a sole sliding farther than this while loaded with its friction saturated is a slip
# (metrics.closed_loop_metrics' foot_slip_*; the default walk unpushed, DMPC, after the 0.1 s
# settle: 0.36 / 0.44 mm left / right, at touch-down and lift-off, and 6.9 / 7.0 mm of
# soft-contact creep in foot_travel_*; `jaxdmpc run --set scenario.push_amplitude=0`,
# 2026-12-20)
SLIP_LIMIT = 0.02
# A rollout succeeds when it neither falls nor stops, no sole slips, every recorded signal is
# finite, and no controller call failed (a planner that returned no plan, or a whole-body QP
# replaced by its fallback, is not the framework under test holding the robot up).
METRICS = (
    "fallen",
    "survival_time",
    "stopped",
    "cop_rms",
    "cop_max",
    "cop_rms_critical",
    "cop_max_critical",
    "nu_max",
    "nu_max_critical",
    "slip_time",
    "foot_slip_left",
    "foot_slip_right",
    "foot_travel_left",
    "foot_travel_right",
    "com_height_min",
    "com_height_max",
    "com_height_range",
    "cop_outside_support_max",
    "cop_outside_support_time",
    "wbc_not_converged_steps",
    "wbc_failed_steps",
    "planner_failed_calls",
    "solver_iterations_mean",
    "solver_iterations_max",
    "solver_not_converged_steps",
    "solver_nonfinite_steps",
    "finite",
)


# The meaning of the metric columns; a checkpoint of another format is refused on --resume
# (2: no-window metrics NaN instead of 0, controller health over the survival span, success
# needing healthy controllers; 3: slips read from the friction pyramid, foot_slip_* the
# travel of saturated soles, foot_travel_* added, slip_time the time with one saturated;
# 4: the rows of the grid, a walk of push amplitude 0 once, not once per push direction and
# time; no critical-window figures for a walk that fell inside a window; the CoP's distance
# to the double support taken to the soles' convex hull, not their bounding box; 5: the CoP
# from each contact's force at the point its solve used, not at the slot's point after the
# step (up to 79 mm apart at a toe-off, measure.solved_contacts), ``fallen`` judged on the
# state recorded at its step, not the next one (falls 2 ms later), a window measured in full
# before a fall no longer voided by a rounding of its end).
RESULTS_FORMAT = 5


class SweepError(JaxdmpcError):
    """A checkpoint that cannot be used (another sweep's, corrupt or partial)."""


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A parsed sweep: the base scenario, the planners, the axes' values, the chunk size."""

    name: str
    base: Config
    axes: dict[str, tuple]
    chunk: int
    text: str  # canonical text: base scenario TOML + axes, what the checkpoints are tied to
    random_axes: tuple[str, ...] = ()  # the axes drawn from a distribution (reports bin them)

    @property
    def hash(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]


def _number(field: str, v: Any) -> float:
    return check_real(field, v, what="a finite number")


def _values(name: str, spec: Any, rng: np.random.Generator, base: Config, field: str) -> tuple:
    if isinstance(spec, list):
        if not spec:
            raise ConfigError(field, spec, "a non-empty list, a range or a distribution")
        vals = tuple(spec)
    elif isinstance(spec, dict):
        if "distribution" in spec:
            keys = {"distribution", "low", "high", "samples"}
            if set(spec) != keys or spec["distribution"] != "uniform":
                raise ConfigError(field, spec, "{distribution = 'uniform', low, high, samples}")
            n = spec["samples"]
            if not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
                raise ConfigError(f"{field}.samples", n, "an integer >= 1")
            if name in STATIC_AXES:
                raise ConfigError(
                    field, spec, "a list or a range: the planner and the horizons are not drawn"
                )
            lo, hi = _number(f"{field}.low", spec["low"]), _number(f"{field}.high", spec["high"])
            if not hi > lo:
                raise ConfigError(f"{field}.high", hi, f"> low = {lo} (an empty distribution)")
            # The bounds, not only this seed's draws: otherwise a file would be accepted for
            # some run.seed and refused for others. Both ends count (numpy's uniform may
            # round a draw up to high).
            for key, v in (("low", lo), ("high", hi)):
                try:
                    _check_axis(name, (v,), base)
                except ConfigError as e:
                    raise ConfigError(f"{field}.{key}", v, e.allowed) from e
            vals = tuple(float(v) for v in rng.uniform(lo, hi, n))
        else:
            if set(spec) != {"start", "stop", "num"}:
                raise ConfigError(field, spec, "{start, stop, num} (a range) or a distribution")
            n = spec["num"]
            if not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
                raise ConfigError(f"{field}.num", n, "an integer >= 1 (an empty range)")
            a = _number(f"{field}.start", spec["start"])
            b = _number(f"{field}.stop", spec["stop"])
            if n > 1 and not b > a:
                raise ConfigError(f"{field}.stop", b, f"> start = {a} (an empty range)")
            vals = tuple(float(v) for v in np.linspace(a, b, n))
            if name in HORIZON_AXES and all(float(v).is_integer() for v in vals):
                vals = tuple(int(v) for v in vals)  # a range of whole steps: horizons
    else:
        raise ConfigError(field, spec, "a non-empty list, a range or a distribution")
    return vals


def _check_axis(name: str, vals: tuple, base: Config, field: str = "") -> tuple:
    field = field or f"axes.{name}"
    if name == "planner":
        return planners.check_all(field, vals)
    if name in HORIZON_AXES:
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
            raise ConfigError(field, list(vals), "integers")
        N = base.dmpc.n_preview
        bad = [v for v in vals if not 1 <= v <= N]
        if bad:
            raise ConfigError(field, bad[0], f"a horizon in [1, dmpc.n_preview = {N}] steps")
        return vals
    if not all(is_real(v) for v in vals):
        raise ConfigError(field, list(vals), "finite numbers")
    vals = tuple(float(v) for v in vals)
    if name in ("mu", "mu_hat") and min(vals) <= 0:
        raise ConfigError(field, min(vals), "friction coefficients > 0")
    if name == "push_amplitude" and min(vals) < 0:
        raise ConfigError(field, min(vals), "amplitudes >= 0")
    if name == "push_jitter":
        if max(abs(v) for v in vals) > JITTER_MAX:
            bad = max(vals, key=abs)
            raise ConfigError(
                field,
                bad,
                f"relative changes of the push in [-{JITTER_MAX}, {JITTER_MAX}] (replicates a "
                "hair apart; a larger change is another push: use push_amplitude)",
            )
    if name == "push_time" and base.scenario.pushes:
        first = min(p.t for p in base.scenario.pushes)
        duration = base.scenario.resolved_duration(base.walk)
        last = max(p.t for p in base.scenario.pushes)
        bad = [v for v in vals if first + v < 0 or last + v >= duration]
        if bad:
            raise ConfigError(
                field,
                bad[0],
                f"shifts in [{-first:g}, {duration - last:g}) s, so that every push (starts "
                f"{first:g} to {last:g} s) starts inside the run (0 to {duration:g} s)",
            )
    return vals


def _check_distinct(field: str, vals: tuple, name: str = "") -> None:
    """A value listed twice would run the same rollouts twice and weight the success rates;
    push directions are compared modulo 360 deg (0 and 360 are one push), push jitters as
    the float32 factor 1 + j the pushes reach the rollout in (replicates closer than its
    spacing at 1, 1.2e-7, are one walk twice, and would also shrink the spread)."""
    seen: dict = {}
    for v in vals:
        if name == "push_direction":
            key = round(v % 360.0, 9) % 360.0
        elif name == "push_jitter":
            key = float(np.float32(1.0 + v))
        else:
            key = v
        if key in seen:
            if name == "push_jitter":
                allowed = (
                    f"replicates apart in float32 (1 + {v!r} rounds to 1 + {seen[key]!r}: the "
                    "same push; keep them 2e-7 or more apart)"
                )
            else:
                allowed = (
                    f"distinct values (it is repeated in {list(vals)}: each repeat runs the "
                    "same rollouts again and weights the rates"
                    + (", directions modulo 360 deg)" if name == "push_direction" else ")")
                )
            raise ConfigError(field, v, allowed)
        seen[key] = v


def _check_groups(axes: dict, base: Config) -> None:
    """Every (n_b, n_s, n_t) group builds a valid DMPCConfig of the base's preview length."""
    N = base.dmpc.n_preview
    names = [k for k in HORIZON_AXES if k in axes]
    for combo in itertools.product(*(axes[k] for k in names)):
        kw = dict(zip(names, combo, strict=True))
        n_b, n_s = kw.get("n_b", base.dmpc.n_b), kw.get("n_s", base.dmpc.n_s)
        if max(n_b, n_s) != N:
            field = "axes.n_b" if "n_b" in kw else "axes.n_s"
            raise ConfigError(
                field,
                n_b if field == "axes.n_b" else n_s,
                f"horizons with max(n_b, n_s) = dmpc.n_preview = {N} in every group (group "
                f"n_b = {n_b}, n_s = {n_s}; the schedule previews {N} steps: set "
                f"dmpc.n_preview in sweep.set for another length)",
            )
        try:
            dataclasses.replace(base.dmpc, **kw)
        except ConfigError as e:
            key = e.field.split(".")[-1]
            field = f"axes.{key}" if key in kw else e.field
            raise ConfigError(field, e.value, f"{e.allowed} (in the group {kw})") from e


def loads_sweep(text: str, *, source: str = "sweep", overrides=(), base_dir: str = ".") -> Sweep:
    """Parse a sweep's TOML text (see the module docstring); ``overrides`` apply to the base."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(source, str(e), "valid TOML") from e
    for key in data:
        if key not in ("sweep", "axes"):
            raise ConfigError(key, data[key], "one of ['sweep', 'axes']")
    sw = data.get("sweep", {})
    allowed = {"name", "base", "planners", "chunk", "set"}
    for key in sw:
        if key not in allowed:
            raise ConfigError(f"sweep.{key}", sw[key], f"one of {sorted(allowed)}")
    for key in ("name", "base"):
        if key in sw and not isinstance(sw[key], str):
            raise ConfigError(f"sweep.{key}", sw[key], "a string")
    # the name is the default results folder (sweeps/NAME): no path of its own
    if "name" in sw and not (NAME_RE.fullmatch(sw["name"]) and sw["name"].strip(".")):
        raise ConfigError(
            "sweep.name", sw["name"], "letters, digits, '_', '.' and '-' (not only dots)"
        )
    if "set" in sw and not (
        isinstance(sw["set"], list) and all(isinstance(x, str) for x in sw["set"])
    ):
        raise ConfigError("sweep.set", sw["set"], "a list of 'key=value' strings")
    if "planners" in sw and not (
        isinstance(sw["planners"], list)
        and sw["planners"]
        and all(isinstance(x, str) for x in sw["planners"])
    ):
        raise ConfigError(
            "sweep.planners",
            sw["planners"],
            f"a non-empty list of planners ({list(PLANNERS)} or those of jaxdmpc.planners)",
        )
    base_path = sw.get("base", "")
    sets = list(sw.get("set", [])) + list(overrides)
    path = os.path.join(base_dir, base_path) if base_path else None
    base = load_config(path, sets)
    chunk = sw.get("chunk", 0)
    if not (isinstance(chunk, int) and not isinstance(chunk, bool) and chunk >= 0):
        raise ConfigError("sweep.chunk", chunk, "an integer >= 0 (0: automatic)")
    raw_axes = dict(data.get("axes", {}))
    if "seed" in raw_axes:
        raise ConfigError(
            "axes.seed",
            raw_axes["seed"],
            "no seed axis: the rollouts are deterministic, and random axes are drawn from "
            "run.seed (set it with sweep.set = ['run.seed=N']; more draws: more samples)",
        )
    if "planners" in sw and "planner" in raw_axes:
        raise ConfigError("sweep.planners", sw["planners"], "absent when axes.planner is given")
    # the planners are reported under the key the user wrote (or the base's run.planners)
    fields = {n: f"axes.{n}" for n in AXES}
    if "planner" not in raw_axes:
        fields["planner"] = "sweep.planners" if "planners" in sw else "run.planners"
    raw_axes.setdefault("planner", sw.get("planners", list(base.run.planners)))
    rng = np.random.default_rng(base.run.seed)
    axes = {}
    for name in AXES:  # a fixed order: static (group) axes first
        if name in raw_axes:
            vals = _values(name, raw_axes[name], rng, base, fields[name])
            axes[name] = _check_axis(name, vals, base, fields[name])
            # lists, directions of any form (a range 0 to 360 holds its first push twice),
            # and jitters of any form (a range or draws closer than float32 resolves)
            if isinstance(raw_axes[name], list) or name in ("push_direction", "push_jitter"):
                _check_distinct(fields[name], axes[name], name)
    for name in raw_axes:
        if name not in AXES:
            raise ConfigError(f"axes.{name}", raw_axes[name], f"one of {list(AXES)}")
    if "dmpc" not in axes["planner"]:
        for name in HORIZON_AXES:
            if name in axes:
                raise ConfigError(
                    f"axes.{name}",
                    raw_axes[name],
                    f"a horizon of the DMPC, and no planner is 'dmpc' ({fields['planner']} = "
                    f"{list(axes['planner'])}): the baselines do not read it, every value "
                    "would repeat the same walks",
                )
    _check_groups(axes, base)
    for name in ("push_amplitude", *PUSH_SHAPE_AXES):
        if name in axes and not base.scenario.pushes:
            raise ConfigError(
                f"axes.{name}",
                raw_axes[name],
                "an axis of the pushes, and scenario.pushes is empty (every value would repeat "
                "the same walk)",
            )
    amps = axes.get("push_amplitude", (base.scenario.push_amplitude,))
    for name in PUSH_SHAPE_AXES:
        if name in axes and max(amps) == 0:
            source = (
                f"axes.push_amplitude = {list(amps)}"
                if "push_amplitude" in axes
                else "scenario.push_amplitude = 0 and no push_amplitude axis"
            )
            raise ConfigError(
                f"axes.{name}",
                raw_axes[name],
                f"an axis of the pushes, and every push amplitude is 0 ({source}): every value "
                "would repeat the same unpushed walk",
            )
    name = sw.get("name", "sweep")
    canon = (
        dump_toml(base) + "\n# axes\n" + json.dumps(axes, sort_keys=True) + f"\n# chunk {chunk}\n"
    )
    random_axes = tuple(
        n for n in axes if isinstance(raw_axes[n], dict) and "distribution" in raw_axes[n]
    )
    return Sweep(name=name, base=base, axes=axes, chunk=chunk, text=canon, random_axes=random_axes)


def load_sweep(path: str, overrides=()) -> Sweep:
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as e:
        raise ConfigError("sweep", path, f"a readable sweep TOML file ({e})") from e
    return loads_sweep(text, source=path, overrides=overrides, base_dir=os.path.dirname(path))


def grid(sw: Sweep) -> list[dict]:
    """Every rollout's parameters (the Cartesian product, static axes outermost). An axis a
    rollout does not read holds None in its row, and the row comes once, not once per value
    of that axis (the same walk again, weighting its rates): the DMPC's horizons in a
    baseline's rows, the push direction, time and jitter in the rows of push amplitude 0."""
    names = list(sw.axes)
    base_amp = sw.base.scenario.push_amplitude
    rows, seen = [], set()
    for planner in sw.axes["planner"]:
        levels = [
            (planner,)
            if k == "planner"
            else (None,)
            if k in HORIZON_AXES and planner != "dmpc"
            else v
            for k, v in sw.axes.items()
        ]
        for combo in itertools.product(*levels):
            row = dict(zip(names, combo, strict=True))
            if row.get("push_amplitude", base_amp) == 0:
                row.update({k: None for k in PUSH_SHAPE_AXES if k in row})
            key = tuple(row.values())
            if key not in seen:  # product order kept: the static groups stay contiguous
                seen.add(key)
                rows.append(row)
    return rows


# ----------------------------------------------------------------------------- execution
def _push_forces(cfg: Config, t: np.ndarray, row: dict) -> np.ndarray:
    from .sim.closed_loop import push_profile

    amp = row.get("push_amplitude", cfg.scenario.push_amplitude)
    amp *= 1.0 + (row.get("push_jitter") or 0.0)  # None: a walk of amplitude 0
    ang = math.radians(row.get("push_direction") or 0.0)  # None: a walk of amplitude 0
    shift = row.get("push_time") or 0.0
    rot = np.array(
        [[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0], [0, 0, 1]]
    )
    pushes = [
        dataclasses.replace(p, t=p.t + shift, force=tuple(rot @ np.asarray(p.force)))
        for p in cfg.scenario.pushes
    ]
    return push_profile(t, pushes, amp)


def _group_config(sw: Sweep, row: dict) -> tuple[Config, str]:
    cfg = sw.base
    kw = {k: row[k] for k in HORIZON_AXES if row.get(k) is not None}
    if kw:
        cfg = dataclasses.replace(cfg, dmpc=dataclasses.replace(cfg.dmpc, **kw))
    return cfg, row["planner"]


def auto_chunk(steps: int, device=None, max_chunk: int = 8192) -> int:
    """Rollouts per device and chunk. CPU: 4 (a checkpoint every minute or so of work).
    Accelerators: as many as fit in half of the device's memory (``memory_stats``'
    ``bytes_limit``; 16 GiB assumed where it is not reported), counting per rollout its
    per-step records (:data:`RECORD_FLOATS` float32 words a physics step) and its working
    state (:data:`WORKING_BYTES`), at most ``max_chunk``."""
    device = device or jax.local_devices()[0]
    if device.platform == "cpu":
        return 4
    try:
        limit = int((device.memory_stats() or {}).get("bytes_limit", 16 << 30))
    except Exception:  # memory_stats is optional per backend
        limit = 16 << 30
    per_rollout = 4 * RECORD_FLOATS * steps + WORKING_BYTES
    return int(max(1, min(max_chunk, (limit // 2) // per_rollout)))


# What one rollout of a sweep keeps per physics step (cop 2, nu 1, com 3, foot forces 2 x 3,
# foot velocities 2 x 3, friction use 2, five flags) and, in round figures, its working
# state (mjx.Data, the planner's and the QP's state, the XLA temporaries of a vmapped step,
# measured on the CPU at about 0.3 MB per environment) with a factor of 4 of margin.
RECORD_FLOATS = 25
WORKING_BYTES = 4 << 20


def steps_of(cfg: Config) -> int:
    """Physics steps of one rollout of the scenario ``cfg``."""
    return int(round(cfg.scenario.resolved_duration(cfg.walk) / cfg.sim.physics_dt))


class _Slim(dict):
    __getattr__ = dict.__getitem__


def _metrics_rows(out, n: int, zmp, ref, cfg: Config, push_times) -> list[dict]:
    rows = []
    for i in range(n):
        o = jax.tree.map(lambda x, i=i: x[i], out)
        steps = _Slim(
            cop=o["cop"],
            nu=o["nu"],
            com=o["com"],
            foot_force=o["foot_force"],
            foot_vel=o["foot_vel"],
            friction_use=o["friction_use"],
            fallen=o["fallen"],
            stopped=o["stopped"],
            wbc_converged=o["wbc_converged"],
            wbc_failed=o["wbc_failed"],
        )
        plans = _Slim(iterations=o["iterations"], flags=o["flags"], failed=o["plan_failed"])
        m = closed_loop_metrics(
            _Slim(steps=steps, plans=plans),
            zmp,
            ref,
            cfg.sim.physics_dt,
            push_times[i],
            cfg.scenario.com_height,
        )
        rows.append(m)
    return rows


@dataclasses.dataclass(frozen=True)
class _Hosts:
    """Where this process stands among the processes of a sweep.

    One process (the default, or ``devices`` given): it runs the whole chunk on its devices.
    Under ``jax.distributed`` (``jax.process_count() > 1``): every process runs the same
    groups and chunks; chunk rows are dealt to the global devices in order (process 0's
    local devices first), each process computes its rows' metrics, and the metric rows are
    gathered (``process_allgather``) so that every process holds the same results. Every
    process takes part in each orbax checkpoint save (orbax writes the replicated arrays
    from process 0); process 0 alone writes the results (to a folder every process can
    read: on several machines a shared file system), the others wait at a barrier.
    """

    local_devices: tuple
    n_devices: int  # over all processes
    index: int
    count: int

    @classmethod
    def detect(cls, devices=None) -> _Hosts:
        if devices is not None or jax.process_count() == 1:
            devs = tuple(jax.devices() if devices is None else devices)
            return cls(devs, len(devs), 0, 1)
        per = collections.Counter(d.process_index for d in jax.devices())
        if len(set(per.values())) != 1:
            raise SweepError(
                f"jax.distributed: every process needs the same number of local devices "
                f"(found {dict(per)}); start one process per host with the same devices each"
            )
        local = tuple(jax.local_devices())
        return cls(local, jax.device_count(), jax.process_index(), jax.process_count())

    @property
    def primary(self) -> bool:
        return self.index == 0

    def own(self, chunk: int) -> slice:
        k = chunk // self.count
        return slice(self.index * k, (self.index + 1) * k)

    def gather(self, local_values: np.ndarray) -> np.ndarray:
        if self.count == 1:
            return local_values
        from jax.experimental import multihost_utils

        # float64 metrics travel as raw uint32 words: with x64 off, JAX would round them to
        # float32, and the table would differ from a one-process sweep's.
        words = np.ascontiguousarray(local_values, np.float64).view(np.uint32)
        out = np.asarray(multihost_utils.process_allgather(words, tiled=True), np.uint32)
        return np.ascontiguousarray(out).view(np.float64)

    def barrier(self, name: str) -> None:
        if self.count > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices(name)


def _make_group_fn(cfg: Config, planner: str, robot, devices):
    from .mjx_comparison import planner_gains
    from .sim import closed_loop as cl

    gains, lmpc_r = planner_gains(cfg, planner)
    base_w = cfg.weights.to_weights(jnp.float32)

    def one(mu, mu_hat, push, schedule):
        m = robot.mjx_model
        gid = robot.model.geom("floor").id
        m = m.tree_replace({"geom_friction": m.geom_friction.at[gid, 0].set(mu)})
        w = base_w._replace(mu=mu_hat)
        r = cl.rollout(
            planner,
            robot,
            cfg.sim,
            cfg.wbc,
            cfg.dmpc,
            w,
            schedule._replace(push=push),
            cfg.scenario.com_height,
            mjx_model=m,
            zmp_gains=gains,
            lmpc_r=lmpc_r,
            cmpc=cfg.constrained_mpc,
        )
        s, p = r.steps, r.plans
        return {
            "cop": s.cop,
            "nu": s.nu,
            "com": s.com[:, :1, :],
            "foot_force": s.foot_force,
            "foot_vel": s.foot_vel,
            "friction_use": s.friction_use,
            "fallen": s.fallen,
            "stopped": s.stopped,
            "wbc_converged": s.wbc_converged,
            "wbc_failed": s.wbc_failed,
            "iterations": p.iterations,
            "flags": p.flags,
            "plan_failed": p.failed,
        }

    def local(mu, mu_hat, push, schedule):
        return cl.rollout_batch(lambda a, b, c: one(a, b, c, schedule))(mu, mu_hat, push)

    local_jit = jax.jit(local)

    def sharded(mu, mu_hat, push, schedule):
        """The chunk split evenly over the devices, each device running the same
        single-device program on its slice (dispatched asynchronously, so the devices run
        at once). Not one SPMD program over a mesh: XLA's partitioner makes the HLO, and with
        it the float rounding, depend on the mesh size, and results would change with the
        device count (measured: 1e-6 relative on standing walks, different fall times on
        chaotic ones)."""
        n = len(devices)
        k = mu.shape[0] // n
        outs = []
        for i, dev in enumerate(devices):
            sl = slice(i * k, (i + 1) * k)
            args = jax.device_put((mu[sl], mu_hat[sl], push[sl], schedule), dev)
            outs.append(local_jit(*args))
        return jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *outs)

    return sharded


def _checkpoint_manager(out_dir: str):
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(
        os.path.abspath(os.path.join(out_dir, "checkpoints")),
        options=ocp.CheckpointManagerOptions(max_to_keep=2, create=True),
    )


def _digest(arr: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(arr).tobytes()).hexdigest()


def _diff_text(old: str, new: str) -> str:
    """The lines of a sweep's canonical text that differ: the base config's keys, the axes
    and the chunk ("# chunk N" marks it; "# axes" marks where the axes start)."""

    def lines(text):
        kept = [ln.removeprefix("# ") if ln.startswith("# chunk") else ln
                for ln in text.splitlines()]  # fmt: skip
        return [ln for ln in kept if ln.strip() and not ln.startswith("#")]

    o, n = lines(old), lines(new)
    gone = [ln for ln in o if ln not in n]
    added = [ln for ln in n if ln not in o]
    return "; ".join([f"was '{a}'" for a in gone[:5]] + [f"now '{b}'" for b in added[:5]])


# What a sweep's numbers depend on besides its sweep file, recorded in every checkpoint. A
# resume refuses a checkpoint of another float32 product precision or backend (the results
# would mix two numerics: TF32 products made the whole-body QP fail on an H100,
# jaxdmpc.linalg.true_float32); another device kind or library version is warned about and
# resumed (a patch release or another card of the same backend: the metrics are meant to
# agree). A checkpoint written before these were recorded is resumed with a warning (its
# chunks' settings unknown; meta "environment_since_step" says from which step they are).
ENV_REFUSED = ("matmul_precision", "backend")
ENV_WARNED = ("device_kind", "jax", "jaxlib", "mujoco", "jaxdmpc")


class SweepWarning(UserWarning):
    """A resume that goes on, with something to know (an older checkpoint used, another
    library version or device kind than the checkpoint's)."""


def environment(devices=None) -> dict:
    """The float32 matrix-product precision (:func:`jaxdmpc.linalg.matmul_precision`), the
    backend and device kind of ``devices`` (default: JAX's), and the jax, jaxlib, mujoco and
    jaxdmpc versions: see :data:`ENV_REFUSED`."""
    import jaxlib
    import mujoco

    from . import __version__
    from .linalg import matmul_precision

    dev = (list(devices) if devices is not None else jax.devices())[0]
    return {
        "matmul_precision": matmul_precision(),
        "backend": dev.platform,
        "device_kind": dev.device_kind,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "mujoco": mujoco.__version__,
        "jaxdmpc": __version__,
    }


# The package's modules that decide a sweep's numbers (all but the command line, the report
# and figures, and the benchmarks), digested at a resume: a change of the library's code
# between a sweep's runs is refused, as a custom planner's is (a version number stays the
# same across a development tree's edits; the table would mix two codes).
_NOT_RESULTS = ("cli.py", "sweep_report.py", "plotting.py", "benchmarks")


@functools.cache
def library_digest() -> str:
    """sha256 of the result-deciding sources of the installed jaxdmpc (its ``.py`` modules
    and packaged configs, less :data:`_NOT_RESULTS`), names and contents."""
    root = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if d not in _NOT_RESULTS and d != "__pycache__")
        for f in sorted(filenames):
            if f in _NOT_RESULTS or not f.endswith((".py", ".toml")):
                continue
            path = os.path.join(dirpath, f)
            h.update(os.path.relpath(path, root).encode() + b"\0")
            with open(path, "rb") as fh:
                h.update(fh.read() + b"\0")
    return h.hexdigest()


class _Unusable(Exception):
    """A checkpoint step that cannot be read back (corrupt, partial, another grid)."""


def _read_step(mgr, step: int, sw: Sweep, n_rows: int):
    import orbax.checkpoint as ocp

    try:
        meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        state = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))[
            "state"
        ]
    except Exception as e:
        raise _Unusable(f"corrupt or partial ({type(e).__name__}: {e})") from e
    if meta.get("format") != RESULTS_FORMAT:
        raise SweepError(
            f"checkpoint {step} in {mgr.directory} holds results of format "
            f"{meta.get('format', 1)}, this version writes format {RESULTS_FORMAT} (rows or "
            f"metrics computed otherwise): delete the checkpoints folder to start over"
        )
    if meta.get("hash") != sw.hash:
        raise SweepError(
            f"the checkpoint in {mgr.directory} belongs to another sweep (hash "
            f"{meta.get('hash')}, this one {sw.hash}): {_diff_text(meta.get('text', ''), sw.text)}"
        )
    values = np.asarray(state["values"])
    done = np.asarray(state["done"])
    if values.shape != (n_rows, len(METRICS)) or done.shape != (n_rows,):
        raise _Unusable(
            f"partial: values {values.shape}, done {done.shape}, for a grid of {n_rows} rows "
            f"and {len(METRICS)} metrics"
        )
    if _digest(values) != meta.get("digest"):
        raise _Unusable("corrupt (digest mismatch)")
    return values, done, meta


def _check_environment(meta: dict, env: dict, step: int, where: str) -> None:
    if not any(k in meta for k in ENV_REFUSED):
        warnings.warn(
            f"checkpoint {step} in {where} does not record the float32 product precision and "
            f"backend it was computed with (written by an older jaxdmpc): resuming it with "
            f"this run's ({', '.join(f'{k} = {env[k]!r}' for k in ENV_REFUSED)}); if those "
            f"differed, the results mix them",
            SweepWarning,
            stacklevel=3,
        )
        return
    for k in ENV_REFUSED:
        if meta.get(k) != env[k]:
            raise SweepError(
                f"checkpoint {step} in {where} was computed with {k} = {meta.get(k)!r}, this "
                f"run has {k} = {env[k]!r}: a resume would mix the two in one table; resume "
                f"with the checkpoint's {k}, or use a new --out"
            )
    if (
        "library_code" in meta
        and "library_code" in env
        and meta["library_code"] != env["library_code"]
    ):
        raise SweepError(
            f"checkpoint {step} in {where} was computed by jaxdmpc code of digest "
            f"{meta['library_code'][:12]}, this run's is {env['library_code'][:12]} "
            f"(jaxdmpc.sweep.library_digest): a resume would mix two versions of the library "
            f"in one table; resume with the checkpoint's code, or use a new --out"
        )
    code, was = env.get("planner_code", {}), meta.get("planner_code", {})
    for p in sorted(set(code) | set(was)):
        if code.get(p) != was.get(p):
            raise SweepError(
                f"checkpoint {step} in {where} was computed with planner {p!r} of source digest "
                f"{was.get(p)!r}, its code now has {code.get(p)!r}: a resume would mix two "
                f"planners in one table; restore its code, or use a new --out"
            )
    changed = [f"{k} {meta.get(k)!r} -> {env[k]!r}" for k in ENV_WARNED if meta.get(k) != env[k]]
    if changed:
        warnings.warn(
            f"checkpoint {step} in {where} was computed with another {', '.join(changed)}: "
            f"resuming (the metrics are meant not to depend on it)",
            SweepWarning,
            stacklevel=3,
        )


def _restore(mgr, sw: Sweep, n_rows: int, env: dict | None = None):
    """(step, values, done, meta) of the newest usable checkpoint, or None if there is none.

    A step that cannot be read back (corrupt, partial) is skipped with a warning naming it,
    for the next older one; none usable: :class:`SweepError`. A checkpoint of another
    results format or sweep, or of another float32 product precision or backend than
    ``env`` (default: :func:`environment` of JAX's devices), is refused (:data:`ENV_REFUSED`).
    """
    steps = sorted(mgr.all_steps(), reverse=True)
    if not steps:
        return None
    env = environment() if env is None else env
    bad = []
    for step in steps:
        try:
            values, done, meta = _read_step(mgr, step, sw, n_rows)
        except _Unusable as e:
            bad.append(f"checkpoint {step}: {e}")
            if step != steps[-1]:
                warnings.warn(
                    f"checkpoint {step} in {mgr.directory} is unusable ({e}): resuming from an "
                    f"older one",
                    SweepWarning,
                    stacklevel=2,
                )
            continue
        _check_environment(meta, env, step, str(mgr.directory))
        return step, values, done, meta
    raise SweepError(
        f"no usable checkpoint in {mgr.directory}, every one is corrupt or partial "
        f"({'; '.join(bad)}): delete the checkpoints folder to start over"
    )


def _save(mgr, step: int, sw: Sweep, values: np.ndarray, done: np.ndarray, extra=None, env=None):
    """``env``: :func:`environment` of the sweep's devices (default: JAX's)."""
    import orbax.checkpoint as ocp

    env = environment() if env is None else env
    meta = {"hash": sw.hash, "text": sw.text, "digest": _digest(values), "step": step,
            "format": RESULTS_FORMAT, **env, **(extra or {})}  # fmt: skip
    mgr.save(
        step,
        args=ocp.args.Composite(
            state=ocp.args.StandardSave({"values": values, "done": done}),
            meta=ocp.args.JsonSave(meta),
        ),
    )
    mgr.wait_until_finished()


def walk_setup(base: Config):
    """(robot, unpushed schedule, physics-step times (T,)) of a sweep's base scenario: what
    every chunk shares (each row adds its friction and push forces)."""
    from .sim import closed_loop as cl

    robot = cl.make_robot(base.sim, base.scenario.com_height, base.scenario.mu)
    duration = base.scenario.resolved_duration(base.walk)
    n_l = base.zmp_preview.n_preview(base.sim.planner_period)
    sched = cl.make_schedule(base.walk, base.sim, base.dmpc, robot, duration, (), 1.0, n_l)
    return robot, sched, np.arange(sched.zmp.shape[0]) * base.sim.physics_dt


def run_sweep(
    sw: Sweep,
    out_dir: str,
    *,
    resume: bool = False,
    progress: bool = True,
    devices=None,
    stop_after_chunks: int | None = None,
) -> dict:
    """Run (or resume) a sweep; write results, figures and the report to ``out_dir``.

    ``devices``: the devices to shard over in this process (default: every device JAX sees,
    and under ``jax.distributed`` this process's local devices, the chunk being split over
    the devices of all processes).
    ``stop_after_chunks``: stop (as if killed) after that many chunks of this call (tests).
    """
    from . import gait

    os.makedirs(out_dir, exist_ok=True)
    rows = grid(sw)
    n_rows = len(rows)
    hosts = _Hosts.detect(devices)
    devices = hosts.local_devices
    n_dev = hosts.n_devices
    largest = max(
        sum(1 for r in rows if tuple(r.get(k) for k in STATIC_AXES) == key)
        for key in {tuple(r.get(k) for k in STATIC_AXES) for r in rows}
    )
    # Rollouts per device and chunk: the sweep's, else what fits the device memory, evened
    # out over the devices so that the last chunk of the largest group carries little
    # padding. The automatic size depends on the device count, and with it the vmap width and
    # the compiled program: tables identical to the bit across device counts need an explicit
    # ``chunk``. A resume keeps the checkpoint's size.
    if sw.chunk:
        per_device = sw.chunk
    else:
        cap = auto_chunk(steps_of(sw.base))
        n_chunks = -(-largest // (cap * n_dev))
        per_device = -(-largest // (n_chunks * n_dev))
    mgr = _checkpoint_manager(out_dir)
    values = np.full((n_rows, len(METRICS)), np.nan)
    done = np.zeros(n_rows, bool)
    step = 0
    ledger = {"compute_s": 0.0, "computed": 0}  # over every call of this sweep
    env = environment(devices)
    # a custom planner's code (jaxdmpc.planners): its change between runs is refused at resume
    env["planner_code"] = {
        p: planners.source_digest(p) for p in sw.axes["planner"] if p not in PLANNERS
    }
    env["library_code"] = library_digest()
    since = {"environment_since_step": 0}  # the first step that recorded env
    ckpts = os.path.join(out_dir, "checkpoints")
    if resume and mgr.latest_step() is None:
        warnings.warn(
            f"--resume: {ckpts} holds no checkpoint, so there is nothing to resume: starting "
            f"the sweep from its first rollout (is --out the interrupted sweep's folder?)",
            SweepWarning,
            stacklevel=2,
        )
    if mgr.latest_step() is not None:
        if not resume:
            raise SweepError(f"{ckpts} holds a checkpoint: pass --resume, or use a new --out")
        _, values, done, meta = _restore(mgr, sw, n_rows, env)
        per_device = int(meta.get("per_device", per_device))
        ledger = {k: meta.get(k, v) for k, v in ledger.items()}
        # after the newest step, also an unusable one skipped: orbax saves no step at or
        # before its latest
        step = max(mgr.all_steps())
        recorded = any(k in meta for k in ENV_REFUSED)
        since["environment_since_step"] = (
            int(meta.get("environment_since_step", 0)) if recorded else step + 1
        )
    chunk = per_device * n_dev
    resumed_from = int(done.sum())
    base = sw.base
    robot, sched, t = walk_setup(base)
    ref = gait.sample(base.walk, t)
    zmp = np.asarray(sched.zmp)
    groups: dict[tuple, list[int]] = {}
    for i, r in enumerate(rows):
        groups.setdefault(tuple(r.get(k) for k in STATIC_AXES), []).append(i)
    bar = tqdm(
        total=n_rows,
        initial=int(done.sum()),
        desc=sw.name,
        unit="rollout",
        disable=not (progress and hosts.primary),
        smoothing=0.1,
    )
    chunks_run = 0
    t_start = time.perf_counter()
    t_chunk = t_start
    for _key, idxs in groups.items():
        todo = [idxs[k : k + chunk] for k in range(0, len(idxs), chunk)]
        todo = [c for c in todo if not done[c].all()]
        if not todo:
            continue
        cfg, planner = _group_config(sw, rows[idxs[0]])
        fn = _make_group_fn(cfg, planner, robot, devices)
        for c in todo:
            done_before = done[c].copy()  # a resume recomputes a partly done chunk whole
            pad = np.asarray(c + [c[-1]] * (chunk - len(c)))
            mu = np.asarray([rows[i].get("mu", base.scenario.mu) for i in pad], np.float32)
            mu_hat = np.asarray([rows[i].get("mu_hat", base.weights.mu) for i in pad], np.float32)
            push = np.stack([_push_forces(cfg, t, rows[i]) for i in pad]).astype(np.float32)
            mine = hosts.own(len(pad))  # this process's slice of the chunk
            out = fn(mu[mine], mu_hat[mine], push[mine], sched)
            rows_mine = [rows[i] for i in pad[mine]]
            shift = [r.get("push_time") or 0.0 for r in rows_mine]
            amps = [r.get("push_amplitude", base.scenario.push_amplitude) for r in rows_mine]
            pts = [
                [p.t + s for p in cfg.scenario.pushes] if a > 0 else []
                for s, a in zip(shift, amps, strict=True)
            ]
            ms = _metrics_rows(out, len(rows_mine), zmp, ref, cfg, pts)
            local_values = np.asarray(
                [[np.nan if m[k] is None else float(m[k]) for k in METRICS] for m in ms], float
            )
            chunk_values = hosts.gather(local_values)  # (chunk, metrics), in chunk order
            for j, i in enumerate(c):
                values[i] = chunk_values[j]
                done[i] = True
            step += 1
            now = time.perf_counter()
            ledger["compute_s"] += now - t_chunk
            ledger["computed"] += int(np.sum(~done_before))
            _save(mgr, step, sw, values, done, {"per_device": per_device, **ledger, **since}, env)
            t_chunk = time.perf_counter()
            bar.update(len(c))
            chunks_run += 1
            if stop_after_chunks is not None and chunks_run >= stop_after_chunks:
                bar.close()
                return {
                    "stopped_after_chunks": chunks_run,
                    "done": int(done.sum()),
                    "resumed_from": resumed_from,
                }
    bar.close()
    wall = time.perf_counter() - t_start
    table = results_table(rows, values)
    if not hosts.primary:  # one writer of the results: process 0
        hosts.barrier("jaxdmpc_sweep_done")
        return {"done": int(done.sum()), "process": hosts.index}
    write_results(out_dir, table)
    from . import sweep_report

    summary = sweep_report.summarise(sw, table, wall, n_dev, chunk, ledger, resumed_from)
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    # What the checkpoints are tied to (the resolved base scenario, the axes' values, the
    # chunk): a record of the run, not a sweep file to run again.
    with open(os.path.join(out_dir, "sweep_canonical.txt"), "w") as f:
        f.write(sw.text)
    sweep_report.write_report(out_dir, summary, table)
    hosts.barrier("jaxdmpc_sweep_done")
    return summary


def results_table(rows: list[dict], values: np.ndarray) -> list[dict]:
    out = []
    for i, (r, v) in enumerate(zip(rows, values, strict=True)):
        row = {"index": i, **r}
        row.update({k: float(x) for k, x in zip(METRICS, v, strict=True)})
        row["success"] = float(success(row))
        out.append(row)
    return out


def controller_failed(row: dict) -> bool:
    """A planner call returned no plan, a QP was replaced by its fallback, or a signal was
    not finite (a row lacking a column counts as healthy there; a NaN count, as a failure)."""
    return bool(
        not row.get("planner_failed_calls", 0) == 0
        or not row.get("wbc_failed_steps", 0) == 0
        or not row.get("finite", 1) == 1
    )


def success(row: dict) -> bool:
    """See :data:`SLIP_LIMIT`'s note; a NaN metric (a rollout that blew up) is a failure."""
    slips = (row["foot_slip_left"], row["foot_slip_right"])
    return bool(
        row["fallen"] == 0
        and row["stopped"] == 0
        and not controller_failed(row)
        and all(math.isfinite(x) and x < SLIP_LIMIT for x in slips)
    )


def write_results(out_dir: str, table: list[dict]) -> None:
    path = os.path.join(out_dir, "results.csv")
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.Table.from_pylist(table), os.path.join(out_dir, "results.parquet"))
    except ImportError:
        pass


def read_results(out_dir: str) -> list[dict]:
    with open(os.path.join(out_dir, "results.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k, v in r.items():
            if k != "planner":
                try:
                    r[k] = float(v)
                except ValueError:
                    pass
    return rows
