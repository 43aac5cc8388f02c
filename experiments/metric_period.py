"""The DMPC's metric refresh period against the iterations it costs: issue 5's lever.

Reproduces no paper figure. The scaled-gradient metrics (jaxdmpc.preconditioning) are
rebuilt every ``dmpc.metric_period`` iterations; a refresh moves about three iterations'
worth of memory on the GPU (experiments/solver_bytes.py), so a longer period trades
refreshes for iterations. For each period this solves the same random pushed states (one
vmapped solve) and prints the mean / 99th percentile / max iteration count, the unconverged
count and the objective's relative gap to the first period's solutions.

    python experiments/metric_period.py [--batch 512] [--periods 3 4 6 12 50] [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import jax
import numpy as np

import jaxdmpc as jd
from jaxdmpc.batching import chunked_vmap, default_chunk
from jaxdmpc.benchmarks.states import random_pushed_problems


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--periods", type=int, nargs="+", default=[3, 4, 6, 12, 50])
    ap.add_argument("--out", default="experiments/results/metric_period.json")
    args = ap.parse_args(argv)
    base = jd.DMPCConfig()
    batch = random_pushed_problems(base, args.batch, seed=1)
    rows, ref = [], None
    print(f"# {jax.devices()[0].device_kind}, {args.batch} random pushed states (seed 1)")
    print("| metric period | iterations mean | p99 | max | unconverged | max rel. cost gap |")
    print("|---|---|---|---|---|---|")
    for mp in args.periods:
        cfg = dataclasses.replace(base, metric_period=mp)
        sol = jax.jit(chunked_vmap(lambda p, c=cfg: jd.solve(c, p), default_chunk()))(batch)
        it, cost = np.asarray(sol.iterations), np.asarray(sol.cost, np.float64)
        ref = cost if ref is None else ref
        row = {
            "metric_period": mp,
            "mean_iterations": float(it.mean()),
            "p99_iterations": float(np.percentile(it, 99)),
            "max_iterations": int(it.max()),
            "unconverged": int(np.sum(~np.asarray(sol.flags.converged))),
            "max_rel_cost_gap": float(np.max(np.abs(cost - ref) / np.abs(ref))),
        }
        rows.append(row)
        print(
            f"| {mp} | {row['mean_iterations']:.2f} | {row['p99_iterations']:.0f} | "
            f"{row['max_iterations']} | {row['unconverged']} | {row['max_rel_cost_gap']:.1e} |"
        )
    with open(args.out, "w") as f:
        json.dump({"device": jax.devices()[0].device_kind, "batch": args.batch, "rows": rows},
                  f, indent=2)  # fmt: skip
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
