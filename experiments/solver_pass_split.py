"""Where a batched DMPC solve in passes spends its time: each pass's solve against the host
work between passes (finding the unconverged, gathering them, merging their results back).

Reproduces no paper figure; issue 5's question after the H100 kernel profile of 2026-12-24
(BENCHMARKS.md, "The metric refresh without its copies"): the first pass of 9 iterations took
1.05 s of kernel time at batch 524288, the whole solve in passes 9,12,15 2.72 s, while only
14 % of the executed iterations fall after the first pass. This times the phases of
``jaxdmpc.many.solve_many`` one by one (the same steps, each followed by
``block_until_ready``), after an untimed warm-up run that compiles every shape, and the whole
``solve_many`` in the same run for reference::

    python3 experiments/solver_pass_split.py --batch 524288 --out split.json   # a GPU
    python3 experiments/solver_pass_split.py --batch 64                         # the CPU

Prints one row a phase and writes them to ``--out`` (JSON). The phases' sum exceeds the
whole solve's time by the synchronisations this adds between them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from functools import partial

import jax
import jax.numpy as jnp

from jaxdmpc import many
from jaxdmpc.batching import default_chunk
from jaxdmpc.benchmarks.states import random_pushed_problems
from jaxdmpc.problem import DMPCConfig


def _timed(rows, name, fn, **info):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    rows.append({"phase": name, "seconds": time.perf_counter() - t0, **info})
    return out


def phases(cfg: DMPCConfig, problems, passes, chunk) -> list[dict]:
    """solve_many's steps, each timed: the first pass, then per later pass the host's search
    for unconverged instances, their gather, the pass and the merge."""
    rows: list[dict] = []
    bounds = many.pass_bounds(cfg, passes)
    n = jax.tree.leaves(problems)[0].shape[0]
    first = many._pass_fn(dataclasses.replace(cfg, max_iter=bounds[0]), chunk, False)
    sol = _timed(rows, "pass 1 (solve)", lambda: first(problems), iterations=bounds[0],
                 instances=n, batch=n)  # fmt: skip
    log = _timed(rows, "pass 1 (log to max_iter)",
                 lambda: many._extend(sol.log, cfg.max_iter - bounds[0]))  # fmt: skip
    sol = sol._replace(log=log)
    done_at = bounds[0]
    for k, end in enumerate(bounds[1:], start=2):
        todo = _timed(rows, f"pass {k} (host: find the unconverged)", partial(many.continued, sol))
        if todo.size == 0:
            break
        idx = jnp.asarray(many.pad_to_bucket(todo))
        args = _timed(rows, f"pass {k} (gather)",
                      partial(many._take, (problems, sol.state), idx))  # fmt: skip
        step = many._pass_fn(dataclasses.replace(cfg, max_iter=end - done_at), chunk, True)
        sub = _timed(rows, f"pass {k} (solve)", partial(step, args), iterations=end - done_at,
                     instances=int(todo.size), batch=int(idx.size))  # fmt: skip
        merge = partial(many._merge, sol, sub, idx, done_at, cfg.max_iter - end)
        sol = _timed(rows, f"pass {k} (merge)", merge)
        done_at = end
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--passes", default="9,12,15")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    cfg = DMPCConfig()
    passes = tuple(int(x) for x in a.passes.split(","))
    problems = random_pushed_problems(cfg, a.batch, seed=a.batch)
    chunk = default_chunk()
    phases(cfg, problems, passes, chunk)  # warm-up: compiles every pass's shapes
    runs = [phases(cfg, problems, passes, chunk) for _ in range(a.repeats)]
    best = min(runs, key=lambda r: sum(x["seconds"] for x in r))
    jax.block_until_ready(many.solve_many(cfg, problems, passes, chunk))
    whole = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(many.solve_many(cfg, problems, passes, chunk))
        whole.append(time.perf_counter() - t0)
    total = sum(r["seconds"] for r in best)
    dev = jax.devices()[0]
    print(f"# {getattr(dev, 'device_kind', dev)}, batch {a.batch}, passes {a.passes}, "
          f"best of {a.repeats}; jax {jax.__version__}")  # fmt: skip
    print("| phase | seconds | share | iterations | instances | batch |")
    print("|---|---|---|---|---|---|")
    for r in best:
        cells = [r.get(k, "") for k in ("iterations", "instances", "batch")]
        share = 100 * r["seconds"] / total
        print(
            f"| {r['phase']} | {r['seconds']:.4f} | {share:.1f} % | "
            + " | ".join(map(str, cells))
            + " |"
        )
    print(f"phases together {total:.4f} s; solve_many whole {min(whole):.4f} s "
          f"({a.batch / min(whole):.4g} solves/s)")  # fmt: skip
    result = {"device": getattr(dev, "device_kind", str(dev)), "jax": jax.__version__,
              "batch": a.batch, "passes": list(passes), "repeats": a.repeats, "phases": best,
              "phases_seconds": total, "solve_many_seconds": min(whole),
              "date": time.strftime("%Y-%m-%d")}  # fmt: skip
    if a.out:
        with open(a.out, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main()
