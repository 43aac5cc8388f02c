"""The stragglers of the "3, then 6" metric schedule: do they converge if the blocks after the
first pass are 3 iterations long again (``dmpc.metric_first_blocks = [3, 6]``, period 3)?

Reproduces no paper figure; a question of issue 5. On an H100 (BENCHMARKS.md, "The first
block apart") first blocks (3,) with ``metric_period = 6`` solved 1.151x faster than period 3
at batch 524288 but left one state of 524288 unconverged at max_iter (period 3: none; the
H200 with period 6: two). The speed-up is the first pass's (9 iterations, the whole batch:
refreshes at 0 and 3 only); the unconverged states are stragglers, in the later passes. This
solves the bench's own states (``random_pushed_problems(cfg, batch, seed=batch)``, the
default config) by :func:`jaxdmpc.many.solve_many` (default passes) with three schedules
(``--schedules`` gives others, with passes at the block ends at or after 9, 12 and 15):

* ``3``: period 3 (refreshes at 0, 3, 6, 9, 12, ...; passes 9, 12, 15);
* ``3,6``: first block 3, then 6 (0, 3, 9, 15, ...; passes 9, 15, 21);
* ``3,6,3``: first blocks 3 and 6, then 3 (0, 3, 9, 12, 15, ...; passes 9, 12, 15).

It prints the iterations, the unconverged states, the work a GPU batch (one vmap) executes
(:func:`jaxdmpc.benchmarks.solver.executed_work`: iterations and metric blocks a solve) and
the bytes a solve by the H100 kernel listing's model, ``LISTING_KB``: the top level
(set-up, end), one block's refresh and one iteration, in KB an instance, from
``experiments/aot_kernels.py --what solver --batch 65536 --line-search ray`` (the current
library's, BENCHMARKS.md "The batched SPD inverse by a Pallas kernel"; loops these states never
enter left out). On the CPU (chunked vmap); the GPU's rounding differs, so its unconverged
states need not be these. Writes JSON::

    python3 experiments/straggler_period.py [--batch 524288] [--schedules 3 3,6 3,6,3]
        [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

import jaxdmpc as jd
from jaxdmpc.benchmarks.solver import _with_period, executed_work, parse_metric_period
from jaxdmpc.benchmarks.states import random_pushed_problems
from jaxdmpc.many import block_end, default_passes, solve_many

FIRST_PASS = 9  # "running after 9": the first pass of the default schedules here
# KB an instance of the whole solve's compile-only H100 listing (experiments/aot_kernels.py):
# its entry, the loop body with the refresh, the one with the iteration, with the refresh in
# fewer products (2026-12-24, seventh session; ce146ed: 274.0, 506.7, 106.4; the JSONs in
# experiments/results written before ce146ed used 274.0, 506.6 and 137.5), then with the
# batched inverses in the Pallas kernel and B dT applied matrix-free (2026-12-25, eighth
# session; the seventh's: 279.2, 385.8, 106.6)
LISTING_KB = {"top": 114.9, "block": 235.1, "iteration": 103.7}
SCHEDULES = ("3", "3,6", "3,6,3")  # bench solver --metric-periods specs


def scan_passes(cfg) -> tuple[int, ...]:
    """A schedule's passes for ``--schedules`` beyond the three: the block ends at or after
    9, 12 and 15 iterations (the default passes of period 3), below ``max_iter``."""
    ends = sorted({int(block_end(cfg, k)) for k in (9, 12, 15)})
    return tuple(e for e in ends if e < cfg.max_iter)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=524288)
    ap.add_argument("--out", default="experiments/results/straggler_period_cpu.json")
    ap.add_argument("--schedules", nargs="+", default=list(SCHEDULES),
                    help="as bench solver's --metric-periods: K or F1,...,Fm,K")  # fmt: skip
    args = ap.parse_args()
    batch = random_pushed_problems(jd.DMPCConfig(), args.batch, seed=args.batch)
    rows = []
    print(f"# {jax.devices()[0].device_kind}, batch {args.batch} (bench states, seed = batch)")
    print("| schedule | passes | mean | p99 | max | running after 9 | not converged "
          "| executed iterations, blocks | MB a solve (listing) | s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in args.schedules:
        cfg = _with_period(jd.DMPCConfig(), parse_metric_period(name))
        first, period = cfg.metric_first_blocks, cfg.metric_period
        passes = default_passes(cfg) if name in SCHEDULES else scan_passes(cfg)
        t0 = time.perf_counter()
        sol = solve_many(cfg, batch, passes=passes)
        it, conv = np.asarray(sol.iterations), np.asarray(sol.flags.converged)
        dt = time.perf_counter() - t0
        iters, blocks = executed_work(cfg, it, passes)  # one vmap a pass, as on a GPU
        kb = LISTING_KB
        mb = (kb["top"] + blocks * kb["block"] + iters * kb["iteration"]) / 1000
        bad = np.flatnonzero(~conv)
        row = {"schedule": name, "metric_first_blocks": list(first), "metric_period": period,
               "passes": list(passes), "mean": float(it.mean()),
               "p99": float(np.percentile(it, 99)), "max": int(it.max()),
               "running_after_9": float(np.mean(it > FIRST_PASS)),
               "not_converged": int(bad.size), "unconverged_indices": bad.tolist(),
               "executed_iterations_per_solve": iters, "executed_blocks_per_solve": blocks,
               "listing_mb_per_solve": mb, "seconds": dt}  # fmt: skip
        rows.append(row)
        print(f"| {name} | {','.join(map(str, passes))} | {row['mean']:.3f} | {row['p99']:.0f} "
              f"| {row['max']} | {100 * row['running_after_9']:.1f} % | {bad.size} "
              f"{bad.tolist()[:8]} | {iters:.2f}, {blocks:.2f} | {mb:.3f} | {dt:.0f} |",
              flush=True)  # fmt: skip
    with open(args.out, "w") as f:
        json.dump({"device": jax.devices()[0].device_kind, "batch": args.batch,
                   "listing_kb": LISTING_KB, "rows": rows}, f, indent=2)  # fmt: skip
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
