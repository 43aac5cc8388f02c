"""The main job's comparison over push amplitudes (reduced model): max nu and critical CoP error."""

import json
import os

from jaxdmpc import comparison, config
from jaxdmpc.metrics import fmt, rollout_metrics

OUT = os.path.join(os.path.dirname(__file__), "results")


def main(amplitudes=(0.0, 1.0, 2.0, 3.0, 4.0)):
    rows = []
    print("| push amplitude | planner | CoP RMS critical (mm) | max nu | CoM height range (mm) |")
    print("|---|---|---|---|---|")
    for a in amplitudes:
        cfg = config.load_config(None, [f"scenario.push_amplitude={a}"])
        ref, t, forces, c0 = comparison.prepare(cfg)
        pushes = [p.t for p in cfg.scenario.pushes] if a > 0 else []
        for planner in cfg.run.planners:
            rec = comparison.run_planner(cfg, planner, ref, forces, c0, keep_log=False)
            m = rollout_metrics(rec, ref, cfg.dmpc.dt, pushes, cfg.scenario.mu)
            rows.append({"amplitude": a, "planner": planner, **m})
            print(
                f"| {a} | {planner} | {fmt(m['cop_rms_critical'], scale=1e3)} | "
                f"{m['nu_max']:.3f} | "
                f"{1e3 * m['com_height_range']:.1f} |"
            )
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, "pushed_walk.json"), "w") as f:
        json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
