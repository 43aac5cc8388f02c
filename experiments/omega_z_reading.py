"""Omega_z = (3, 1, 0.05) against (30, 10, 0.5): the first plan of the MJX walk, and the walk.

Reproduces no paper figure (the paper gives no Omega_z). README ("Omega_z"): with (3, 1, 0.05)
the optimum of (11a) from the iCub's standing pose (CoM at rest 26 mm off the ZMP reference)
has a first jerk of the wrong sign (-3.6 m/s^3 where the linear MPC gives +2.6) and the MJX
iCub falls within 1.5 s; (30, 10, 0.5), or omega_u = 3e-4, gives the linear MPC's sign.

(1) The first planner call of the MJX closed loop, rebuilt exactly as
``jaxdmpc.sim.closed_loop._rollout`` builds it: the measured CoM of ``initial_data`` (the
standing pose after a full forward), the accelerations of the empty segment (zero), the
schedule's first ZMP preview, z_ref = scenario.com_height, the DMPC warm-started from its
``init_state`` with shift 0, and the linear MPC with r = zmp_preview.r / q_e. Per weight
setting: the DMPC's first jerk (the loop's max_iter, and max_iter 400 to its tolerance), the
centralized float64 optimum's first jerk, the linear MPC's, and the largest distance of the
previewed CoM to the planned support over the preview.

(2) With ``--walk``: ``jaxdmpc run --planners dmpc`` (``--set 'run.planners=["dmpc"]'``) for each
setting, recording ``fallen`` and ``survival_time`` of its summary.json.

    python experiments/omega_z_reading.py [--walk] [--duration 0 (the whole walk)]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from provenance import provenance

from jaxdmpc import centralized, config, mjx_comparison, support
from jaxdmpc import dual_decomposition as dd
from jaxdmpc.baselines import linear_mpc
from jaxdmpc.preview import preview
from jaxdmpc.problem import PreviewProblem
from jaxdmpc.sim import closed_loop as cl
from jaxdmpc.sim import measure

OUTSIDE = 1e-4  # m: a previewed CoM farther than this from the planned support is outside it
SETTINGS = {
    "Omega_z=(3,1,0.05)": ["weights.Omega_z=[3.0,1.0,0.05]"],
    "Omega_z=(30,10,0.5) (default)": [],
    "Omega_z=(3,1,0.05), omega_u=3e-4": ["weights.Omega_z=[3.0,1.0,0.05]", "weights.omega_u=3e-4"],
}


def first_problem(cfg):
    """(PreviewProblem of the loop's first planner call, schedule, measured CoM (3, 3))."""
    robot, sched, _ = mjx_comparison.setup(cfg)
    f32 = jnp.float32
    N = cfg.dmpc.n_preview
    weights = cfg.weights.to_weights(f32)
    with jax.numpy_rank_promotion("allow"):
        d0 = cl.initial_data(robot)
        meas = measure.measure(robot.idx, d0, d0.qacc)
        tilt = cl.torso_tilt(jnp.asarray(robot.torso_nominal, f32), meas, jnp.zeros_like(meas.qd))
    zero2 = jnp.zeros((2,), f32)
    c = jnp.stack([meas.com[0, :2], meas.com[1, :2], zero2])  # the empty segment's acc: 0
    z = jnp.stack([meas.com[0, 2], meas.com[1, 2], jnp.zeros((), f32)])
    a = jnp.stack([tilt[0], tilt[1], zero2])
    zr = jnp.broadcast_to(jnp.asarray([cfg.scenario.com_height, 0.0, 0.0], f32), (N, 3))
    p = PreviewProblem(c, z, a, sched.preview[0], zr, jnp.zeros((N, 3, 2), f32), weights)
    return p, sched, np.asarray(meas.com)


def support_excursion(sched, c0, U, dt):
    """Largest distance (m) of the previewed CoM (steps 1..N) to the planned support."""
    pos = np.asarray(preview(jnp.asarray(c0), jnp.asarray(U), dt).pos, np.float64)
    a = np.asarray(sched.support_a[0], np.float64)
    d = np.asarray(sched.support_d[0], np.float64)
    dist = support.closest_point(pos, a, d)[1]
    out = np.flatnonzero(dist > OUTSIDE)
    return {
        "max_m": float(dist.max()),
        "max_at_step": int(np.argmax(dist)) + 1,
        "first_step_outside": int(out[0]) + 1 if out.size else None,
        "first_time_outside_s": (int(out[0]) + 1) * dt if out.size else None,
        "dist_m_steps_5_10_20_40": [float(dist[k - 1]) for k in (5, 10, 20, 40)],
        "com_x_steps_5_10_20_40": [float(pos[k - 1, 0]) for k in (5, 10, 20, 40)],
    }


def one_setting(label, overrides, duration):
    cfg = config.load_config(None, overrides + [f"scenario.duration={duration}"])
    dcfg = cfg.dmpc
    p, sched, com = first_problem(cfg)
    out = {
        "label": label,
        "overrides": overrides,
        "Omega_z": list(map(float, cfg.weights.Omega_z)),
        "omega_u": cfg.weights.omega_u,
        "com_measured": com[0].tolist(),
        "com_vel_measured": com[1].tolist(),
        "zmp_ref_first": np.asarray(sched.preview[0, 0]).tolist(),
        "com_minus_zmp_ref_first": (com[0, :2] - np.asarray(sched.preview[0, 0])).tolist(),
    }
    solve = jax.jit(dd.solve, static_argnums=0)
    for tag, mi in (("dmpc_loop", dcfg.max_iter), ("dmpc_tol", 400)):
        c = dataclasses.replace(dcfg, max_iter=mi, kernel="xla")
        init = dd.warm_start(c, p, dd.init_state(c, p), 0)  # as the loop's first call
        sol = solve(c, p, init)
        out[tag] = {
            "max_iter": mi,
            "iterations": int(sol.iterations),
            "converged": bool(sol.flags.converged),
            "cost": float(sol.cost),
            "first_jerk_u": np.asarray(sol.U[0]).tolist(),
            "first_jerk_v": float(sol.V[0]),
            "previewed_com_vs_support": support_excursion(sched, p.c0, sol.U, c.dt),
        }
    with jax.enable_x64(True):
        p64 = jax.tree.map(lambda x: jnp.asarray(np.asarray(x), jnp.float64), p)
        ref = centralized.solve_jit(dcfg, p64, "11a", 200)
        out["centralized_f64"] = {
            "iterations": int(ref.iterations),
            "converged": bool(ref.converged),
            "cost": float(ref.cost),
            "first_jerk_u": np.asarray(ref.U[0]).tolist(),
            "first_jerk_v": float(ref.V[0]),
            "previewed_com_vs_support": support_excursion(
                sched, np.asarray(p64.c0), np.asarray(ref.U), dcfg.dt
            ),
        }
    _, lmpc_r = mjx_comparison.planner_gains(cfg, "linear_mpc")
    lm = linear_mpc.solve(
        dcfg.dt, p.c0, sched.preview[0], cfg.scenario.com_height, lmpc_r, cfg.weights.gravity
    )
    out["linear_mpc"] = {
        "r": lmpc_r,
        "first_jerk_u": np.asarray(lm.U[0]).tolist(),
        "previewed_com_vs_support": support_excursion(sched, p.c0, lm.U, dcfg.dt),
    }
    return out


def walk(label, overrides, duration, root):
    out_dir = os.path.join(
        root,
        label.replace(" ", "").replace(",", "_").replace("=", "").replace("(", "").replace(")", ""),
    )
    cmd = [
        os.path.join(os.path.dirname(sys.executable), "jaxdmpc"),
        "run",
        "--no-progress",
        "--out",
        out_dir,
        "--set",
        'run.planners=["dmpc"]',
        "--set",
        f"scenario.duration={duration}",
    ]
    for o in overrides:
        cmd += ["--set", o]
    t0 = time.time()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.time() - t0
    res = {"command": " ".join(cmd[1:]), "returncode": r.returncode, "wall_s": wall}
    if r.returncode != 0:
        res["stderr_tail"] = r.stderr[-2000:]
        return res
    with open(os.path.join(out_dir, "summary.json")) as f:
        s = json.load(f)
    m = s["metrics"]["dmpc"]
    res.update(
        {
            "duration_s": s["duration_s"],
            "fallen": m.get("fallen"),
            "fall_time": m.get("fall_time"),
            "survival_time": m.get("survival_time"),
            "rollout_wall_s": s["wall_time_s"],
        }
    )
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--walk", action="store_true", help="also run the MJX walks")
    ap.add_argument("--duration", type=float, default=0.0, help="walk span, s (0: whole walk)")
    ap.add_argument("--walk-root", default="/tmp/oz_run")
    ap.add_argument("--out", default="experiments/results/omega_z_reading.json")
    args = ap.parse_args(argv)
    t_start = time.time()
    rows = []
    for label, over in SETTINGS.items():
        t0 = time.time()
        rows.append(one_setting(label, over, 0.0))  # the first plan: the whole walk's schedule
        rows[-1]["first_plan_s"] = time.time() - t0
        if args.walk:
            rows[-1]["walk"] = walk(label, over, args.duration, args.walk_root)
        r = rows[-1]
        print(
            f"{label}: dmpc(loop) u0 {r['dmpc_loop']['first_jerk_u']} "
            f"dmpc(tol) u0 {r['dmpc_tol']['first_jerk_u']} "
            f"central u0 {r['centralized_f64']['first_jerk_u']} "
            f"lmpc u0 {r['linear_mpc']['first_jerk_u']} walk {r.get('walk')}",
            flush=True,
        )
    r0 = rows[0]
    print(
        f"\nmeasured CoM {np.round(r0['com_measured'], 4)}, vel "
        f"{np.round(r0['com_vel_measured'], 4)}, first ZMP ref "
        f"{np.round(r0['zmp_ref_first'], 4)}, "
        f"CoM - ref {np.round(r0['com_minus_zmp_ref_first'], 4)} m"
    )
    print(
        f"{'setting':34s} {'solver':18s} {'it':>4s} {'conv':>5s} {'u0_x':>8s} {'u0_y':>8s} "
        f"{'v0':>8s} {'leaves S':>9s} {'x@0.25s':>8s} {'x@0.5s':>8s} {'x@1s':>8s}"
    )
    for r in rows:
        for key in ("dmpc_loop", "dmpc_tol", "centralized_f64", "linear_mpc"):
            s = r[key]
            it = s.get("iterations", "")
            cv = s.get("converged", "")
            v0 = f"{s['first_jerk_v']:8.3f}" if "first_jerk_v" in s else " " * 8
            e = s["previewed_com_vs_support"]
            t_out = e["first_time_outside_s"]
            t_out = "never" if t_out is None else f"{t_out:.3f} s"
            x = e["com_x_steps_5_10_20_40"]
            print(
                f"{r['label']:34s} {key:18s} {it!s:>4s} {cv!s:>5s} {s['first_jerk_u'][0]:8.3f} "
                f"{s['first_jerk_u'][1]:8.3f} {v0} {t_out:>9s} {x[1]:8.4f} {x[2]:8.4f} {x[3]:8.4f}"
            )
        if "walk" in r:
            w = r["walk"]
            print(
                f"{r['label']:34s} MJX walk {w.get('duration_s')} s: fallen {w.get('fallen')} "
                f"fall_time {w.get('fall_time')} survival {w.get('survival_time')} s "
                f"({w['wall_s']:.0f} s wall)"
            )
    out = {
        **provenance(),
        "state": "the MJX closed loop's first planner call "
        "(closed_loop._rollout: initial_data, empty segment, schedule.preview[0])",
        "rows": rows,
        "wall_seconds": time.time() - t_start,
    }
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print("wrote", args.out, f"({out['wall_seconds']:.0f} s)")


if __name__ == "__main__":
    main()
