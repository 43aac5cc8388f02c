"""The paper's dual decomposition (``scheme="dual"``) with a full and a damped dual step.

Reproduces no paper figure (the paper gives no step size for its dual ascent (13c), (14c),
(14d)). ``dmpc.dual_step`` scales the dual Newton step S (jaxdmpc.preconditioning). With the
full step (1.0, the default) the iteration can fall into a cycle on a nonconvex problem: one
primal step per dual step, undamped (a review found n_b = 10, n_s = 16 on the lateral push
stopping at 4.4 times the optimum cost). This solves the benchmark states
(jaxdmpc.benchmarks.states.PUSHES) in float64, with the default horizons and with that
configuration, for each dual step, and prints iterations, convergence and the cost against
the centralized optimum of the same problem.

    python experiments/dual_step.py [--steps 1.0 0.5] [--max-iter 200] [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import jax
import jax.numpy as jnp
from provenance import provenance

import jaxdmpc as jd
from jaxdmpc import centralized
from jaxdmpc.benchmarks.states import PUSHES, walking_problem


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=float, nargs="+", default=[1.0, 0.5])
    ap.add_argument("--max-iter", type=int, default=200)
    ap.add_argument(
        "--dtype",
        choices=["float64", "float32"],
        default="float64",
        help="the solve's dtype (the centralized reference is float64 always)",
    )
    ap.add_argument("--out", default=None,
                    help="default experiments/results/dual_step.json (float64) or "
                    "dual_step_float32.json")  # fmt: skip
    args = ap.parse_args(argv)
    out = args.out or (
        "experiments/results/dual_step.json"
        if args.dtype == "float64"
        else "experiments/results/dual_step_float32.json"
    )
    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    base = jd.DMPCConfig(scheme="dual", max_iter=args.max_iter)
    configs = {
        "default horizons": base,
        "n_b=10 n_s=16 n_t=8": dataclasses.replace(base, n_preview=16, n_b=10, n_s=16, n_t=8),
    }
    rows = []
    for cname, cfg in configs.items():
        for push, spec in PUSHES.items():
            with jax.enable_x64(True):  # the reference: float64 always
                p64 = walking_problem(cfg, spec, jnp.float64)
                opt = float(centralized.solve_jit(cfg, p64, "11a", 200).cost)
            # float32 outside x64 mode, as a user runs it (x64 mode would widen constants)
            with jax.enable_x64(args.dtype == "float64"):
                p = walking_problem(cfg, spec, dtype)
                for ds in args.steps:
                    s = jd.solve_jit(dataclasses.replace(cfg, dual_step=ds), p)
                    rows.append({"config": cname, "state": push, "dual_step": ds,
                                 "iterations": int(s.iterations),
                                 "converged": bool(s.flags.converged), "cost": float(s.cost),
                                 "centralized_cost": opt})  # fmt: skip
                    r = rows[-1]
                    print(f"{cname:22s} {push:17s} dual_step {ds:4.2f}: {r['iterations']:4d} it "
                          f"{'converged' if r['converged'] else 'NOT converged':13s} cost "
                          f"{r['cost']:.6g} (centralized {opt:.6g})", flush=True)  # fmt: skip
    meta = {"max_iter": args.max_iter, "dtype": args.dtype, **provenance()}
    with open(out, "w") as f:
        json.dump({**meta, "rows": rows}, f, indent=1)
    print("wrote", out)


if __name__ == "__main__":
    main()
