"""The fused DMPC kernel against the library's solve on the same random pushed states.

Reproduces no paper figure: issue 5's check that :func:`jaxdmpc.fused.solve_batch` (its
Pallas kernel on a GPU, its vmapped per-instance code elsewhere) returns the solutions of
``vmap(dual_decomposition.solve)``: iteration counts, U, V, W and the cost of (11a).

    python experiments/fused_check.py [--batch 64] [--method auto] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

import jaxdmpc as jd
from jaxdmpc import dual_decomposition as dd
from jaxdmpc import fused
from jaxdmpc.benchmarks.states import random_pushed_problems


def compare(cfg, batch, method="auto", interpret=None) -> dict:
    """Largest differences of the fused solve from vmap(dd.solve) on ``batch``."""
    t0 = time.perf_counter()
    ref = jax.block_until_ready(jax.jit(jax.vmap(lambda p: dd.solve(cfg, p)))(batch))
    t1 = time.perf_counter()
    got = jax.jit(lambda b: fused.solve_batch(cfg, b, method=method, interpret=interpret))(batch)
    got = jax.block_until_ready(got)
    t2 = time.perf_counter()
    it_r, it_g = np.asarray(ref.iterations), np.asarray(got.iterations)
    out = {
        "batch": int(it_r.size),
        "seconds_reference_with_compile": t1 - t0,
        "seconds_fused_with_compile": t2 - t1,
        "mean_iterations_reference": float(it_r.mean()),
        "mean_iterations_fused": float(it_g.mean()),
        "max_iteration_difference": int(np.max(np.abs(it_r - it_g))),
        "share_same_iterations": float(np.mean(it_r == it_g)),
        "converged_reference": int(np.sum(np.asarray(ref.flags.converged))),
        "converged_fused": int(np.sum(np.asarray(got.flags.converged))),
    }
    for f in ("U", "V", "W"):
        a, b = np.asarray(getattr(ref, f)), np.asarray(getattr(got, f))
        scale = np.max(np.abs(a), axis=tuple(range(1, a.ndim)), keepdims=True)
        rel = np.max(np.abs(a - b) / np.maximum(scale, 1e-12), axis=tuple(range(1, a.ndim)))
        out[f"max_rel_{f}"] = float(np.max(rel))
        out[f"p99_rel_{f}"] = float(np.quantile(rel, 0.99))
    cr, cg = np.asarray(ref.cost), np.asarray(got.cost)
    out["max_rel_cost"] = float(np.max(np.abs(cr - cg) / np.abs(cr)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--method", default="auto", choices=["auto", "pallas", "xla"])
    ap.add_argument("--interpret", action="store_true", help="Pallas in interpret mode")
    ap.add_argument("--out", default="experiments/results/fused_check.json")
    args = ap.parse_args(argv)
    cfg = jd.DMPCConfig()
    batch = random_pushed_problems(cfg, args.batch, seed=7)
    res = compare(cfg, batch, args.method, True if args.interpret else None)
    res.update(device=str(jax.devices()[0].device_kind), method=args.method, jax=jax.__version__)
    for k, v in res.items():
        print(f"{k}: {v}")
    with open(args.out, "w") as f:
        json.dump(res, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
