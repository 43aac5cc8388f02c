"""Where a lone DMPC solve's time goes on the CPU: the default solve against variants that
isolate parts of it (parallel line search, metric period 6, the clipped ``bound_step =
"project"``, and ``max_iter=1``: first guess, one metric refresh, one iteration, torso stage,
flags). The five states of ``jaxdmpc bench solver``, ``--rounds`` rounds interleaved (the VM's
noise hits every variant alike), median. Then the fixed parts jitted alone on the nominal
state (median of 200 calls): an empty jitted call (the dispatch floor), the first guess, one
metric refresh, the torso stage.

    python experiments/single_solve_parts.py [--rounds 30]
"""

import argparse
import dataclasses
import time

import jax
import numpy as np

from jaxdmpc import dual_decomposition as dd
from jaxdmpc import preconditioning
from jaxdmpc.benchmarks.states import PUSHES, walking_problem
from jaxdmpc.problem import DMPCConfig


def _seconds(f, *args) -> float:
    """Wall time of one call of the jitted ``f``, its result ready."""
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    return time.perf_counter() - t0


def main(rounds: int) -> None:
    base = DMPCConfig()
    variants = {
        "default": base,
        "parallel line search": dataclasses.replace(base, line_search="parallel"),
        "metric period 6": dataclasses.replace(base, metric_period=6),
        "bound_step project": dataclasses.replace(base, bound_step="project"),
        "max_iter 1 (the fixed part)": dataclasses.replace(base, max_iter=1, metric_period=1),
    }
    solves = {k: jax.jit(lambda p, c=c: dd.solve(c, p)) for k, c in variants.items()}
    problems = [walking_problem(base, PUSHES[n]) for n in PUSHES]
    for f in solves.values():
        for p in problems:
            jax.block_until_ready(f(p))
    times = {k: [] for k in solves}
    for _ in range(rounds):
        for k, f in solves.items():
            times[k] += [_seconds(f, p) for p in problems]
    ref = np.median(times["default"])
    print(f"| variant | median ms | vs default | iterations ({', '.join(PUSHES)}) |")
    print("|---|---|---|---|")
    for k, f in solves.items():
        its = [int(f(p).iterations) for p in problems]
        med = np.median(times[k])
        print(f"| {k} | {1e3 * med:.3f} | {med / ref:.2f} | {its} |")

    p = problems[0]
    s0 = dd.init_state(base, p)
    Hz = preconditioning.height_tracking_hessian(base, p)
    U, V = dd.assemble(base, p, s0)
    parts = {
        "empty jitted call (c0 + 1)": (jax.jit(lambda p: p.c0 + 1), (p,)),
        "first guess (linear MPC, height LQ)": (jax.jit(lambda p: dd.first_guess(base, p)), (p,)),
        "one metric refresh": (jax.jit(lambda p, s: dd._metrics_at(base, p, s, Hz)), (p, s0)),
        "torso stage (11b)": (jax.jit(lambda p, U, V: dd.torso_stage(base, p, U, V)), (p, U, V)),
    }
    print("\n| part, jitted alone | median ms |\n|---|---|")
    for k, (f, args) in parts.items():
        jax.block_until_ready(f(*args))
        ts = [_seconds(f, *args) for _ in range(200)]
        print(f"| {k} | {1e3 * np.median(ts):.3f} |")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=30)
    main(ap.parse_args().rounds)
