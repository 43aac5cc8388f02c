"""Does the DMPC framework's gap to ZMP preview come from the closed loop's settings? The
default walk, unpushed and pushed, with one whole-body-controller or planner-period setting
changed at a time, for the DMPC framework and (where the setting applies) ZMP preview.

The settings the robustness sweeps hold fixed (README, "What the MJX experiment shows"):

  nominal         the default config
  height_pd       DMPC only: its height reference tracked by the stiff height PD of the
                  baselines (wbc.kp_height 400, kd_height 40) in place of the CoM gains (50, 14)
  com_gains_x2    wbc.kp_com 100, kd_com 20 (the CoM task's PD, both frameworks)
  com_gains_x4    wbc.kp_com 200, kd_com 28
  torso_soft      DMPC only: wbc.w_torso 10 (torso task no longer top priority)
  torso_stiff     DMPC only: wbc.kp_torso 200, kd_torso 28
  planner_4ms     sim.planner_period 0.004 (default 0.010)
  planner_20ms    sim.planner_period 0.020
  planned_state   DMPC and linear MPC as pattern generators: each plan starts from the
                  running plan's end state, not the measured robot (sim.planner_state)

Every variant is a static setting: one compile per (variant, framework); about 15 min on the
2-core CPU. Prints a table and writes experiments/results/closed_loop_settings.json (rows of
the variants not rerun are kept).

    python experiments/closed_loop_settings.py [--variants nominal height_pd] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxdmpc.config import load_config
from jaxdmpc.metrics import fmt
from jaxdmpc.mjx_comparison import metrics_of, pushed, rollout_fn, setup

# name: (overrides, frameworks it applies to)
VARIANTS = {
    "nominal": ((), ("dmpc", "zmp_preview")),
    "height_pd": (("wbc.dmpc_height_pd=true",), ("dmpc",)),
    "com_gains_x2": (("wbc.kp_com=100", "wbc.kd_com=20"), ("dmpc", "zmp_preview")),
    "com_gains_x4": (("wbc.kp_com=200", "wbc.kd_com=28"), ("dmpc", "zmp_preview")),
    "torso_soft": (("wbc.w_torso=10",), ("dmpc",)),
    "torso_stiff": (("wbc.kp_torso=200", "wbc.kd_torso=28"), ("dmpc",)),
    "planner_4ms": (("sim.planner_period=0.004",), ("dmpc", "zmp_preview")),
    "planner_20ms": (("sim.planner_period=0.02",), ("dmpc", "zmp_preview")),
    "planned_state": (("sim.planner_state=planned",), ("dmpc", "linear_mpc")),
}
KEYS = ("fallen", "cop_rms", "cop_rms_critical", "cop_max_critical", "nu_max",
        "nu_max_critical", "com_height_range", "foot_slip_left", "foot_slip_right",
        "foot_travel_left", "foot_travel_right",
        "wbc_not_converged_steps", "planner_failed_calls")  # fmt: skip


def run_variant(overrides, planner, amplitudes):
    """Metrics of the default walk under ``overrides`` for each push amplitude."""
    cfg = load_config(overrides=overrides)
    robot, sched0, ref = setup(cfg)
    fn = rollout_fn(cfg, robot, planner)
    w = cfg.weights.to_weights(jnp.float32)
    out = []
    for amp in amplitudes:
        sched, push_times = pushed(cfg, sched0, amp)
        t0 = time.perf_counter()
        roll = jax.tree.map(np.asarray, jax.block_until_ready(fn(w, sched)))
        wall = time.perf_counter() - t0
        m = metrics_of(cfg, roll, sched, ref, push_times)
        out.append((amp, wall, {k: m[k] for k in KEYS}))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--amplitudes", type=float, nargs="+", default=[0.0, 1.0])
    ap.add_argument("--out", default="experiments/results/closed_loop_settings.json")
    args = ap.parse_args(argv)
    rows = []  # rows of other variants already in --out are kept (a rerun of some replaces them)
    if os.path.exists(args.out):
        with open(args.out) as f:
            rows = [r for r in json.load(f)["rows"] if r["variant"] not in args.variants]
    for name in args.variants:
        overrides, planners = VARIANTS[name]
        for planner in planners:
            for amp, wall, m in run_variant(overrides, planner, args.amplitudes):
                rows.append({"variant": name, "overrides": list(overrides), "planner": planner,
                             "amplitude": amp, "wall_s": wall, **m})  # fmt: skip
                print(
                    f"{name:13s} {planner:12s} amp {amp:3.1f} fallen {m['fallen']!s:5s} "
                    f"CoP RMS {1e3 * m['cop_rms']:5.1f} critical "
                    f"{fmt(m['cop_rms_critical'], '5.1f', 1e3)} / max "
                    f"{fmt(m['cop_max_critical'], '6.1f', 1e3)} mm  nu max {m['nu_max']:.3f} "
                    f"dz {1e3 * m['com_height_range']:5.1f} mm  slip "
                    f"{1e3 * max(m['foot_slip_left'], m['foot_slip_right']):5.1f} mm (travel "
                    f"{1e3 * max(m['foot_travel_left'], m['foot_travel_right']):5.1f} mm)",
                    flush=True,
                )
            with open(args.out, "w") as f:  # after each framework: a kill keeps what ran
                json.dump({"machine": jax.devices()[0].device_kind, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
