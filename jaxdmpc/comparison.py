"""The main job: the pushed walk of the default scenario under each planner, with a report.

``run.plant = "mjx"`` (default): the iCub in MJX under the whole-body QP, each planner in the
closed loop of :mod:`jaxdmpc.sim.closed_loop` (the paper's section V). ``run.plant =
"reduced"``: each planner drives its own previewed dynamics (:mod:`jaxdmpc.reduced_sim`).
For every planner of ``run.planners`` one jitted rollout runs; ``summary.json`` holds every
metric per planner, ``report.md`` shows them beside the paper's figures of merit, and the PNG
figures follow Fig. 5-6 and 10-13 (and Fig. 8 as a snapshot strip when MuJoCo can render
offscreen).
"""

from __future__ import annotations

import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from . import gait, plotting, reduced_sim, support
from .baselines import zmp_preview
from .config import Config, config_hash, config_to_dict, dump_toml
from .metrics import CRITICAL_WINDOW, rollout_metrics

PAPER = {"mu_min_dmpc": 0.25, "mu_min_zmp_preview": 0.34, "cop_gain_critical": 0.5, "mu": 0.5}


def prepare(cfg: Config):
    """Sampled walk, push forces and planner inputs shared by every planner."""
    dt = cfg.dmpc.dt
    duration = cfg.scenario.resolved_duration(cfg.walk)
    T = int(round(duration / dt))
    n_pad = max(cfg.dmpc.n_preview, cfg.zmp_preview.n_preview(dt)) + 2
    ref = gait.zmp_reference(cfg.walk, dt, (T + n_pad) * dt)
    t = np.arange(T) * dt
    forces = reduced_sim.push_forces(t, cfg.scenario.pushes, cfg.scenario.push_amplitude)
    c0 = np.zeros((3, 2))
    c0[0] = ref.zmp[0]
    return ref, t, forces, c0


def run_planner(cfg: Config, planner: str, ref, forces, c0, keep_log: bool = True):
    dt = cfg.dmpc.dt
    gains = None
    if planner == "zmp_preview":
        gains = zmp_preview.design(
            dt,
            cfg.scenario.com_height,
            cfg.zmp_preview.n_preview(dt),
            cfg.zmp_preview.q_e,
            cfg.zmp_preview.r,
        )
    w = cfg.weights.to_weights(jnp.float32)
    lmpc_r = cfg.zmp_preview.r / cfg.zmp_preview.q_e
    seg = tuple(jnp.asarray(x, jnp.float32) for x in support.segments(ref))

    @jax.jit
    def go(zmp_ref, forces):
        return reduced_sim.rollout(
            planner,
            cfg.dmpc,
            w,
            zmp_ref,
            forces,
            jnp.asarray(c0, jnp.float32),
            cfg.scenario.com_height,
            gains,
            lmpc_r,
            keep_log=keep_log and planner == "dmpc",
            support=seg,
            cmpc=cfg.constrained_mpc,
        )

    rec = go(jnp.asarray(ref.zmp, jnp.float32), jnp.asarray(forces, jnp.float32))
    return jax.tree.map(np.asarray, jax.block_until_ready(rec))


def run(cfg: Config, out_dir: str, progress: bool = True) -> dict:
    """Run every planner of the config, write figures, summary.json and report.md."""
    if cfg.run.plant == "mjx":
        from . import mjx_comparison

        return mjx_comparison.run(cfg, out_dir, progress)
    os.makedirs(out_dir, exist_ok=True)
    ref, t, forces, c0 = prepare(cfg)
    dt = cfg.dmpc.dt
    push_times = [p.t for p in cfg.scenario.pushes if cfg.scenario.push_amplitude > 0]
    records, metrics, timings = {}, {}, {}
    bar = tqdm(cfg.run.planners, desc="rollouts", unit="planner", disable=not progress)
    for planner in bar:
        bar.set_postfix_str(planner)
        t0 = time.perf_counter()
        rec = run_planner(cfg, planner, ref, forces, c0)
        timings[planner] = time.perf_counter() - t0
        records[planner] = rec
        metrics[planner] = rollout_metrics(rec, ref, dt, push_times, cfg.scenario.mu)
    figures = plotting.rollouts(records, dt, out_dir)
    conv = None
    if "dmpc" in records and records["dmpc"].log is not None:
        rec = records["dmpc"]
        k = int(round(push_times[0] / dt)) if push_times else len(t) // 2
        k = min(k + 1, len(t) - 1)  # the first planner call that measures the push
        log = jax.tree.map(lambda x: x[k], rec.log)
        conv = plotting.convergence(
            log,
            os.path.join(out_dir, "convergence.png"),
            int(rec.iterations[k]),
            title=f"DMPC at t = {k * dt:.3f} s (push instant)",
        )
        figures.append(conv)
    summary = {
        "config_hash": config_hash(cfg),
        "plant": "reduced model (jerk-driven CoM/height/torso integrators, push on the CoM)",
        "duration_s": float(len(t) * dt),
        "dt": dt,
        "push_times_s": push_times,
        "critical_window_s": CRITICAL_WINDOW,
        "true_mu": cfg.scenario.mu,
        "metrics": metrics,
        "wall_time_s": timings,
        "figures": [os.path.basename(f) for f in figures],
    }
    return write_outputs(cfg, out_dir, summary, report)


def write_outputs(cfg: Config, out_dir: str, summary: dict, report_fn) -> dict:
    """Complete ``summary`` (machine, the paper's figures, the config) and write
    summary.json, config.toml and report.md (``report_fn(summary)``) to ``out_dir``."""
    summary.update(
        machine=f"{platform.machine()} {os.cpu_count()} cores, jax {jax.__version__} "
        f"{jax.default_backend()}",
        paper=PAPER,
        config=config_to_dict(cfg),
    )
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    with open(os.path.join(out_dir, "config.toml"), "w") as f:
        f.write(dump_toml(cfg))
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write(report_fn(summary))
    return summary


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def metrics_table(m: dict, keys) -> list[str]:
    """A markdown table, a row per metric of ``keys`` and a column per planner of ``m``."""
    rows = ["| metric | " + " | ".join(m) + " |", "|---|" + "---|" * len(m)]
    return rows + [f"| {k} | " + " | ".join(_fmt(m[p][k]) for p in m) + " |" for k in keys]


def paper_claims(d: dict, z: dict, lin: dict | None = None) -> list[str]:
    """The table of the paper's figures of merit against the measured DMPC (``d``) and ZMP
    Preview Control (``z``) metrics; with ``lin`` (the linear MPC's), the CoP rows against it
    too: the paper's baseline, "an unconstrained implementation of the ZMP Preview Control
    as described in [2]", reads as Kajita's pattern generator and as the unconstrained MPC
    replanning from the measured state, and the two differ in the closed loop."""
    rows = [
        "| claim | paper | measured here |",
        "|---|---|---|",
        f"| required friction (max nu), DMPC | 0.25 | {d['nu_max']:.3f} |",
        f"| required friction (max nu), ZMP Preview Control | 0.34 | {z['nu_max']:.3f} |",
    ]
    if lin is not None:
        rows.append(f"| required friction (max nu), linear MPC | - | {lin['nu_max']:.3f} |")
    for name, b in (("ZMP Preview Control", z), ("the linear MPC", lin)):
        if b is None:
            continue
        for stat in ("RMS", "max"):
            key = f"cop_{stat.lower()}_critical"
            rows.append(
                f"| CoP tracking better in critical intervals ({stat}), against {name} | "
                f"> 50% | {gain(d[key], b[key])} |"
            )
    rows.append(
        f"| CoM height varies under DMPC, fixed under ZMP preview | yes | "
        f"{d['com_height_range'] * 1000:.1f} mm vs {z['com_height_range'] * 1000:.1f} mm |"
    )
    return rows


def gain(a: float, b: float) -> str:
    """Relative improvement of a over b, as '+35%' ('n/a' where either was not measured)."""
    if a is None or b is None:
        return "n/a"
    return f"{100 * (1 - a / b):+.0f}%" if b > 0 else "n/a"


def report(summary: dict) -> str:
    if summary.get("plant_kind") == "mjx":
        from . import mjx_comparison

        return mjx_comparison.report(summary)
    m = summary["metrics"]
    keys = (
        "cop_rms", "cop_rms_critical", "cop_max_critical", "nu_max", "nu_max_critical",
        "slip_time", "com_height_range", "cop_outside_support_max", "cop_outside_support_time",
        "solver_iterations_mean", "solver_iterations_max", "solver_not_converged_steps",
        "contact_lost_steps", "finite",
    )  # fmt: skip
    lines = [
        "# DMPC against the baselines: pushed walk (reduced model)",
        "",
        f"Plant: {summary['plant']}. Duration {summary['duration_s']:.2f} s at dt = "
        f"{summary['dt']} s; pushes at {summary['push_times_s']} s; critical windows "
        f"{summary['critical_window_s']} s after each push onset; true floor friction "
        f"{summary['true_mu']}. Machine: {summary['machine']}. Config hash "
        f"`{summary['config_hash']}`.",
        "",
        *metrics_table(m, keys),
        "",
        "## Against the paper's figures of merit",
        "",
    ]
    if "dmpc" in m and "zmp_preview" in m:
        lines += [
            *paper_claims(m["dmpc"], m["zmp_preview"], m.get("linear_mpc")),
            "",
            "The paper's numbers come from a full iCub under a whole-body controller in "
            "Arboris; these come from the reduced model, where each planner's own model is "
            "exact. They compare what each planner asks of the contact, not what a robot "
            "achieves.",
            "",
        ]
    lines += [f"![{f}]({f})" for f in summary["figures"]]
    return "\n".join(lines) + "\n"
