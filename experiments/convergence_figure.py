"""Fig. 5-6: per-iteration J^b, J^s and consensus residuals of the DMPC on known states."""

import os

import jaxdmpc as jd
from jaxdmpc import plotting
from jaxdmpc.benchmarks.states import PUSHES, walking_problem

OUT = os.path.join(os.path.dirname(__file__), "results")


def main():
    os.makedirs(OUT, exist_ok=True)
    cfg = jd.DMPCConfig()
    for name in ("nominal", "lateral_0.6"):
        sol = jd.solve_jit(cfg, walking_problem(cfg, PUSHES[name]))
        path = plotting.convergence(
            sol.log,
            os.path.join(OUT, f"convergence_{name}.png"),
            int(sol.iterations),
            title=f"{name}: {int(sol.iterations)} iterations",
        )
        print(
            f"{name}: {int(sol.iterations)} iterations, converged={bool(sol.flags.converged)},"
            f" wrote {path}"
        )


if __name__ == "__main__":
    main()
