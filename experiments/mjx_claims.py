"""Why the paper's claims do or do not hold on the MJX iCub: the default pushed walk under ZMP
Preview Control and under the DMPC with one ingredient changed at a time.

Variants (DMPC weights are traced: one compile for all of them):
  nominal        the default config
  no_slippage    omega_s = 0 (G^s without h^s: no friction term)
  no_torso_cost  omega_t = 0 (the torso stage (11b) keeps only H^w)
  stiff_height   Omega_z x 10 (CoM height nearly fixed)
  free_height    Omega_z / 3
  jerk_x3        omega_u x 3
and ZMP Preview Control and the linear MPC for reference, each pushed (default amplitude) and
unpushed. Prints a table and writes experiments/results/mjx_claims.json.

    python experiments/mjx_claims.py [--amplitudes 0 1] [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxdmpc.config import load_config
from jaxdmpc.metrics import fmt
from jaxdmpc.mjx_comparison import metrics_of, pushed, rollout_fn, setup

VARIANTS = {
    "nominal": {},
    "no_slippage": {"omega_s": 0.0},
    "no_torso_cost": {"omega_t": 0.0},
    "stiff_height": {"Omega_z": (300.0, 100.0, 5.0)},
    "free_height": {"Omega_z": (10.0, 10.0 / 3, 0.5 / 3)},
    "jerk_x3": {"omega_u": 3 * 9.62e-5},
}
KEYS = ("fallen", "cop_rms", "cop_rms_critical", "cop_max_critical", "nu_max",
        "nu_max_critical", "com_height_range")  # fmt: skip


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--amplitudes", type=float, nargs="+", default=[0.0, 1.0])
    ap.add_argument("--out", default="experiments/results/mjx_claims.json")
    args = ap.parse_args(argv)
    cfg = load_config()
    robot, sched0, ref = setup(cfg)
    rows = []
    fns = {p: rollout_fn(cfg, robot, p) for p in ("dmpc", "zmp_preview", "linear_mpc")}
    for amp in args.amplitudes:
        sched, push_times = pushed(cfg, sched0, amp)
        runs = [("zmp_preview", "zmp_preview", {}), ("linear_mpc", "linear_mpc", {})]
        runs += [("dmpc", name, kw) for name, kw in VARIANTS.items()]
        for planner, name, kw in runs:
            w = dataclasses.replace(cfg.weights, **kw).to_weights(jnp.float32)
            t0 = time.perf_counter()
            roll = jax.tree.map(np.asarray, jax.block_until_ready(fns[planner](w, sched)))
            m = metrics_of(cfg, roll, sched, ref, push_times)
            row = {"amplitude": amp, "planner": planner, "variant": name, "weights": kw,
                   "wall_s": time.perf_counter() - t0, **{k: m[k] for k in KEYS}}  # fmt: skip
            rows.append(row)
            print(
                f"amp {amp:3.1f} {name:14s} fallen {m['fallen']!s:5s} CoP RMS "
                f"{1e3 * m['cop_rms']:5.1f} mm  critical RMS "
                f"{fmt(m['cop_rms_critical'], '5.1f', 1e3)} max "
                f"{fmt(m['cop_max_critical'], '6.1f', 1e3)} mm  nu max {m['nu_max']:.3f} "
                f"(critical {fmt(m['nu_max_critical'], '.3f')})  dz "
                f"{1e3 * m['com_height_range']:.1f} mm",
                flush=True,
            )
    with open(args.out, "w") as f:
        json.dump({"machine": jax.devices()[0].device_kind, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
