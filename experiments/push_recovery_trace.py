"""Trace of the DMPC framework's loss of balance at twice the paper's push (the sweep's
amplitude-2 falls): CoM, torso tilt, CoP, contact and DMPC iterations around the pushes.

    python experiments/push_recovery_trace.py [--planner dmpc] [--amplitude 2.0] [--mu 0.5]
        [--set key=value ...]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from jaxdmpc.config import load_config
from jaxdmpc.mjx_comparison import rollout_fn, setup


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planner", default="dmpc")
    ap.add_argument("--amplitude", type=float, default=2.0)
    ap.add_argument("--mu", type=float, default=0.5)
    ap.add_argument("--from-time", type=float, default=1.9)
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="further config overrides, e.g. sim.planner_state=planned",
    )
    a = ap.parse_args(argv)
    cfg = load_config(
        overrides=[f"scenario.push_amplitude={a.amplitude}", f"scenario.mu={a.mu}", *a.set]
    )
    robot, sched, _ = setup(cfg)
    fn = rollout_fn(cfg, robot, a.planner)
    r = jax.tree.map(np.asarray, fn(cfg.weights.to_weights(jnp.float32), sched))
    s, dt, n_sub = r.steps, cfg.sim.physics_dt, cfg.sim.substeps
    k_fall = int(np.argmax(s.fallen)) if s.fallen.any() else None
    print(f"{a.planner}: fall registered at", None if k_fall is None else f"{k_fall * dt:.3f} s")
    end = min((k_fall or len(s.fallen)) + 30, len(s.fallen))
    for k in range(int(a.from_time / dt), end, 25):
        print(
            f"t={k * dt:.3f} com={np.round(s.com[k, 0], 3)} tilt={np.round(s.torso[k], 3)} "
            f"cop={np.round(s.cop[k], 3)} ref={np.round(np.asarray(sched.zmp[k]), 3)} "
            f"contact={s.contact[k]} nu={s.nu[k]:.2f} "
            f"planner_iters={r.plans.iterations[k // n_sub]}"
        )


if __name__ == "__main__":
    main()
