"""The paper's dual decomposition against ADMM: iterations and gap to the centralized optimum."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp

import jaxdmpc as jd
from jaxdmpc import centralized
from jaxdmpc.benchmarks.states import PUSHES, walking_problem

OUT = os.path.join(os.path.dirname(__file__), "results")
VARIANTS = {
    "dual (paper), dual Newton step": dict(scheme="dual", dual_step=1.0),
    "dual (paper), half dual step (default)": dict(scheme="dual", dual_step=0.5),
    "dual (paper), plain gradient": dict(scheme="dual", preconditioner="none"),
    "admm, no relaxation": dict(scheme="admm", admm_relaxation=1.0),
    "admm (default), relaxation 1.5": dict(scheme="admm"),
}


def main():
    base = jd.DMPCConfig()
    with jax.enable_x64(True):
        ref = {
            n: float(
                centralized.solve_jit(base, walking_problem(base, v, jnp.float64), "11a", 200).cost
            )
            for n, v in PUSHES.items()
        }
    rows = []
    print("| variant | " + " | ".join(PUSHES) + " |")
    print("|---|" + "---|" * len(PUSHES))
    for label, kw in VARIANTS.items():
        cfg = dataclasses.replace(base, **kw)
        cells = []
        for name, push in PUSHES.items():
            s = jd.solve_jit(cfg, walking_problem(cfg, push))
            gap = (float(s.cost) - ref[name]) / ref[name]
            rows.append(
                {
                    "variant": label,
                    "state": name,
                    "iterations": int(s.iterations),
                    "converged": bool(s.flags.converged),
                    "gap": gap,
                }
            )
            cells.append(
                f"{int(s.iterations)}{'' if s.flags.converged else ' (not conv.)'}, gap {gap:.0e}"
            )
        print(f"| {label} | " + " | ".join(cells) + " |")
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, "scheme_comparison.json"), "w") as f:
        json.dump({"max_iter": base.max_iter, "rows": rows, "centralized": ref}, f, indent=2)


if __name__ == "__main__":
    main()
