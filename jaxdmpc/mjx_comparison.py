"""The main job on the MJX iCub: each planner's framework (Fig. 7) on the pushed walk.

One jitted closed-loop rollout per planner (:func:`jaxdmpc.sim.closed_loop.rollout`), a
progress bar fed from inside the scan, then metrics (:func:`jaxdmpc.metrics.
closed_loop_metrics`), figures in the spirit of Fig. 10-13, the DMPC convergence figures
(Fig. 5-6) at the first planner call after the push, a snapshot strip (Fig. 8) and an MP4
when MuJoCo can render offscreen, ``summary.json`` and ``report.md``.
"""

from __future__ import annotations

import os
import time
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from . import gait, plotting
from .baselines import zmp_preview
from .comparison import metrics_table, paper_claims, write_outputs
from .config import Config, config_hash
from .metrics import CRITICAL_WINDOW, closed_loop_metrics
from .sim import closed_loop as cl


def setup(cfg: Config):
    """(robot, schedule, ZMP reference at the physics rate, duration) of the scenario."""
    robot = cl.make_robot(cfg.sim, cfg.scenario.com_height, cfg.scenario.mu)
    duration = cfg.scenario.resolved_duration(cfg.walk)
    n_l = cfg.zmp_preview.n_preview(cfg.sim.planner_period)
    sched = cl.make_schedule(
        cfg.walk, cfg.sim, cfg.dmpc, robot, duration, cfg.scenario.pushes,
        cfg.scenario.push_amplitude, n_l,
    )  # fmt: skip
    T = sched.zmp.shape[0]
    ref = gait.sample(cfg.walk, np.arange(T) * cfg.sim.physics_dt)
    return robot, sched, ref


def pushed(cfg: Config, schedule, amplitude: float):
    """(``schedule`` with the scenario's pushes at ``amplitude`` times
    ``scenario.push_amplitude``, the push times: none when that product is 0)."""
    amp = amplitude * cfg.scenario.push_amplitude
    t = np.arange(schedule.zmp.shape[0]) * cfg.sim.physics_dt
    push = jnp.asarray(cl.push_profile(t, cfg.scenario.pushes, amp), jnp.float32)
    return schedule._replace(push=push), [p.t for p in cfg.scenario.pushes if amp > 0]


def metrics_of(cfg: Config, roll, schedule, ref, push_times) -> dict:
    """:func:`jaxdmpc.metrics.closed_loop_metrics` of a rollout of the config's scenario."""
    return closed_loop_metrics(
        roll, np.asarray(schedule.zmp), ref, cfg.sim.physics_dt, push_times,
        cfg.scenario.com_height,
    )  # fmt: skip


def planner_gains(cfg: Config, planner: str):
    """(ZMP preview gains at the planner period or None, the linear MPC's jerk weight): the
    baselines' settings of the closed loop, shared by the main job and the sweeps."""
    gains = None
    if planner == "zmp_preview":
        gains = zmp_preview.design(
            cfg.sim.planner_period,
            cfg.scenario.com_height,
            cfg.zmp_preview.n_preview(cfg.sim.planner_period),
            cfg.zmp_preview.q_e,
            cfg.zmp_preview.r,
        )
    return gains, cfg.zmp_preview.r / cfg.zmp_preview.q_e


def rollout_fn(cfg: Config, robot, planner: str, keep_log=False, keep_frames=False, progress=None):
    """A jitted ``(weights, schedule) -> Rollout`` for one planner of the config."""
    gains, lmpc_r = planner_gains(cfg, planner)

    def go(weights, schedule):
        return cl.rollout(
            planner, robot, cfg.sim, cfg.wbc, cfg.dmpc, weights, schedule,
            cfg.scenario.com_height, zmp_gains=gains, lmpc_r=lmpc_r, keep_log=keep_log,
            keep_frames=keep_frames, progress=progress, cmpc=cfg.constrained_mpc,
        )  # fmt: skip

    return jax.jit(go)


def render(robot, frames: np.ndarray, fps: float, out_dir: str, n_strip: int = 6) -> list[str]:
    """Snapshot strip (PNG) and MP4 of qpos ``frames`` (F, nq); [] with a notice if MuJoCo
    cannot render offscreen here."""
    import warnings

    import mujoco

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # GLFW's "no DISPLAY" warnings before the error
            renderer = mujoco.Renderer(robot.model, 240, 320)
    except Exception as e:  # no GL backend (EGL / OSMesa) on this machine
        print(
            f"note: no offscreen OpenGL for MuJoCo here ({type(e).__name__}); "
            "snapshots and MP4 skipped (set MUJOCO_GL=egl or osmesa where available)"
        )
        return []
    import matplotlib.pyplot as plt

    d = mujoco.MjData(robot.model)
    cam = mujoco.MjvCamera()
    cam.distance, cam.azimuth, cam.elevation = 2.0, 90.0, -10.0
    images = []
    for q in frames:
        d.qpos[:] = q
        mujoco.mj_forward(robot.model, d)
        cam.lookat[:] = [d.subtree_com[0][0], 0.0, 0.45]
        renderer.update_scene(d, camera=cam)
        images.append(renderer.render().copy())
    renderer.close()
    paths = []
    pick = np.linspace(0, len(images) - 1, n_strip).round().astype(int)
    fig, axes = plt.subplots(1, n_strip, figsize=(2.2 * n_strip, 2.0))
    for ax, i in zip(np.atleast_1d(axes), pick, strict=True):
        ax.imshow(images[i])
        ax.set_title(f"t = {i / fps:.2f} s", fontsize=8)
        ax.axis("off")
    paths.append(plotting.save(fig, os.path.join(out_dir, "snapshots.png"), dpi=100))
    mp4 = os.path.join(out_dir, "walk.mp4")
    if _write_mp4(mp4, images, fps):
        paths.append(mp4)
    return paths


def _write_mp4(path: str, images, fps: float) -> bool:
    """MP4 through imageio's ffmpeg plugin, else OpenCV's writer; False with a notice if
    neither is installed."""
    errors = []
    try:
        import imageio.v2 as imageio

        imageio.mimsave(path, images, fps=fps)
        return True
    except Exception as e:  # imageio or its ffmpeg plugin missing
        errors.append(f"imageio: {type(e).__name__}")
    try:
        import cv2

        h, w = images[0].shape[:2]
        vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        for im in images:
            vw.write(cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
        vw.release()
        if os.path.getsize(path) > 0:
            return True
        errors.append("cv2: empty file")
    except Exception as e:  # OpenCV missing
        errors.append(f"cv2: {type(e).__name__}")
    print(f"note: MP4 skipped ({', '.join(errors)}: install imageio[ffmpeg] or opencv)")
    return False


def run(cfg: Config, out_dir: str, progress: bool = True) -> dict:
    os.makedirs(out_dir, exist_ok=True)
    t_setup = time.perf_counter()
    robot, sched, ref = setup(cfg)
    dt = cfg.sim.physics_dt
    J = sched.preview.shape[0]
    push_times = [p.t for p in cfg.scenario.pushes if cfg.scenario.push_amplitude > 0]
    weights = cfg.weights.to_weights(jnp.float32)
    records, metrics, timings, rolls = {}, {}, {}, {}
    for planner in cfg.run.planners:
        bar = tqdm(total=J, desc=f"{planner:>11}", unit="period", disable=not progress)
        done = [0]

        def advance(j, bar=bar, done=done):
            j = int(np.max(np.asarray(j)))
            bar.update(j - done[0])
            done[0] = j

        fn = rollout_fn(cfg, robot, planner, keep_log=planner == "dmpc", keep_frames=True,
                        progress=advance if progress else None)  # fmt: skip
        t0 = time.perf_counter()
        roll = jax.tree.map(np.asarray, jax.block_until_ready(fn(weights, sched)))
        timings[planner] = time.perf_counter() - t0
        bar.update(J - done[0])
        bar.close()
        rolls[planner] = roll
        metrics[planner] = metrics_of(cfg, roll, sched, ref, push_times)
        s = roll.steps
        records[planner] = SimpleNamespace(
            cop=s.cop, zmp_ref=np.asarray(sched.zmp), nu=s.nu, z=s.com[:, :, 2], force=s.push
        )
    figures = plotting.rollouts(records, dt, out_dir)
    if "dmpc" in rolls and rolls["dmpc"].plans.log is not None:
        plans = rolls["dmpc"].plans
        j = int(np.ceil(push_times[0] / cfg.sim.planner_period)) + 1 if push_times else J // 2
        j = min(j, J - 1)
        log = jax.tree.map(lambda x: x[j], plans.log)
        figures.append(
            plotting.convergence(
                log,
                os.path.join(out_dir, "convergence.png"),
                int(plans.iterations[j]),
                title=f"DMPC at t = {j * cfg.sim.planner_period:.2f} s (push instant)",
            )
        )
    media = []
    for planner in ("dmpc", "zmp_preview"):
        if planner in rolls and rolls[planner].plans.qpos is not None:
            sub = os.path.join(out_dir, f"render_{planner}")
            os.makedirs(sub, exist_ok=True)
            frames = rolls[planner].plans.qpos[:: max(1, int(round(0.04 / cfg.sim.planner_period)))]
            got = render(robot, frames, 25.0, sub)
            media += [os.path.relpath(p, out_dir) for p in got]
            if not got:
                os.rmdir(sub)
                break
    summary = {
        "plant_kind": "mjx",
        "config_hash": config_hash(cfg),
        "plant": f"{cfg.sim.robot} in MuJoCo MJX (nq {robot.model.nq}, nv {robot.model.nv}, "
        f"{robot.idx.total_mass:.2f} kg) under the whole-body QP",
        "duration_s": float(sched.zmp.shape[0] * dt),
        "physics_dt": dt,
        "planner_period": cfg.sim.planner_period,
        "push_times_s": push_times,
        "critical_window_s": CRITICAL_WINDOW,
        "true_mu": cfg.scenario.mu,
        "controller_mu": cfg.weights.mu,
        "metrics": metrics,
        "wall_time_s": timings,
        "setup_time_s": time.perf_counter() - t_setup - sum(timings.values()),
        "figures": [os.path.basename(f) for f in figures],
        "media": media,
    }
    return write_outputs(cfg, out_dir, summary, report)


KEYS = (
    "fallen", "survival_time", "cop_rms", "cop_rms_critical", "cop_max_critical", "nu_max",
    "nu_max_critical", "slip_time", "foot_slip_left", "foot_slip_right", "foot_travel_left",
    "foot_travel_right", "com_height_range",
    "cop_outside_support_max", "cop_outside_support_time", "wbc_not_converged_steps",
    "wbc_failed_steps", "planner_failed_calls", "solver_iterations_mean",
    "solver_iterations_max", "solver_not_converged_steps", "stopped", "finite",
)  # fmt: skip


def report(summary: dict) -> str:
    m = summary["metrics"]
    lines = [
        "# DMPC against the baselines: the pushed walk of the iCub in MJX",
        "",
        f"Plant: {summary['plant']}. {summary['duration_s']:.2f} s at {summary['physics_dt']} s "
        f"physics / whole-body control, planner every {summary['planner_period']} s; pushes "
        f"at {summary['push_times_s']} s; critical windows {summary['critical_window_s']} s "
        f"after each push onset; floor friction {summary['true_mu']}, controller estimate "
        f"{summary['controller_mu']}. Machine: {summary['machine']}. Config hash "
        f"`{summary['config_hash']}`. Lengths in m, times in s.",
        "",
        *metrics_table(m, KEYS),
        "",
        "## Against the paper's figures of merit",
        "",
    ]
    if "dmpc" in m and "zmp_preview" in m:
        d, z = m["dmpc"], m["zmp_preview"]
        lines += [
            *paper_claims(d, z, m.get("linear_mpc")),
            f"| both walk the pushed plan without falling | yes | DMPC fell: {d['fallen']}, "
            f"ZMP preview fell: {z['fallen']} |",
            "",
            "The paper's nu is the friction the contact requires; the lowest floor friction at "
            "which a walk survives (mu_min) is a sweep's result (`jaxdmpc sweep`), and max nu "
            "bounds it from above for a controller that does not adapt.",
            "",
        ]
    lines += [f"![{f}]({f})" for f in summary["figures"]]
    if summary.get("media"):
        lines += ["", "Snapshots and video: " + ", ".join(summary["media"])]
    return "\n".join(lines) + "\n"
