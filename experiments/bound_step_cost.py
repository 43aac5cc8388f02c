"""What the two-metric step (``dmpc.bound_step``) costs where constraint (2) does not bind.

The two-metric direction sweeps the bound-active pivots in a ``lax.while_loop`` that runs no
iteration where nothing binds (under ``vmap``: in the whole batch), so its cost there is a
few elementwise operations and the loop's predicate per subproblem step. This times the
batched solve of random pushed walking states (none binds) with ``bound_step = "project"``
and ``"two_metric"``, interleaved round by round in one process (the VM's timings drift by up
to 2x within minutes), and prints the medians and their ratio.

  python experiments/bound_step_cost.py [--batch 256] [--rounds 7] [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import numpy as np

from jaxdmpc import dual_decomposition as dd
from jaxdmpc.batching import chunked_vmap, default_chunk
from jaxdmpc.benchmarks.solver import machine
from jaxdmpc.benchmarks.states import random_pushed_problems
from jaxdmpc.problem import DMPCConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--out", default="bound_step_cost.json")
    args = ap.parse_args()
    base = DMPCConfig()
    batch = random_pushed_problems(base, args.batch, seed=args.batch)
    fns, iters = {}, {}
    for mode in ("project", "two_metric"):
        c = dataclasses.replace(base, bound_step=mode)
        f = jax.jit(chunked_vmap(lambda p, c=c: dd.solve(c, p).iterations, default_chunk()))
        fns[mode] = f.lower(batch).compile()
        iters[mode] = float(np.mean(fns[mode](batch)))
    times = {m: [] for m in fns}
    for _ in range(args.rounds):
        for mode, f in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(batch))
            times[mode].append(time.perf_counter() - t0)
    med = {m: float(np.median(t)) for m, t in times.items()}
    print(f"# batch {args.batch}, {args.rounds} interleaved rounds, {machine()['device']}")
    print("| bound_step | mean iterations | median s | us/solve |")
    print("|---|---|---|---|")
    for m in fns:
        print(f"| {m} | {iters[m]:.2f} | {med[m]:.4f} | {1e6 * med[m] / args.batch:.1f} |")
    ratio = med["two_metric"] / med["project"]
    print(f"two_metric / project time: {ratio:.3f}")
    with open(args.out, "w") as fh:
        json.dump(
            {
                "machine": machine(),
                "batch": args.batch,
                "times_s": times,
                "median_s": med,
                "mean_iterations": iters,
                "ratio": ratio,
            },
            fh,
            indent=2,
        )


if __name__ == "__main__":
    main()
