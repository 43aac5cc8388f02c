"""How many ADMM iterations the constrained linear MPC needs, and at which rho.

States: the default walk at six samples: the initial double support (feet side by side),
left, right, left and right stance, and a double support with the feet one step apart; all
but the last with a CoM velocity that makes the unconstrained linear MPC's preview leave the
shrunk support (by 30-121 mm; the last, k = 150, stays inside: no constraint binds).
Reference: the float64 solve after 3000 iterations (the tests check
it against scipy's SLSQP on the half-plane QP, to 1e-5 m of ZMP). For each rho and iteration
count, float32 and cold (no warm start: the closed loops warm-start from the previous plan),
the largest relative error of the first jerk over the states and the largest distance of
the plan's ZMP outside the support. Both the constrained ZMP tracking (q = 1, the default)
and the trajectory-free scheme (q = 0).

    python experiments/constrained_mpc_convergence.py [--out FILE]

(default FILE: experiments/results/constrained_mpc_convergence.json)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxdmpc import gait, support
from jaxdmpc.baselines import constrained_mpc as cm

DT, N, Z_C, G = 0.025, 40, 0.53, 9.81
STATES = [(20, (0.0, 0.5)), (60, (0.0, 0.0)), (80, (0.0, 0.35)), (100, (0.3, -0.2)),
          (126, (0.2, 0.3)), (150, (0.1, 0.1))]  # fmt: skip
ITERS = (10, 20, 40, 80, 160, 320)


def instances():
    plan = gait.WalkPlan()
    ref = gait.zmp_reference(plan, DT, plan.duration + N * DT)
    out = []
    for k, vel in STATES:
        c0 = np.zeros((3, 2))
        c0[0], c0[1] = ref.zmp[k], vel
        a, d = support.segments(ref, np.arange(k + 1, k + N + 1))
        out.append((c0, ref.zmp[k + 1 : k + N + 1], a, d))
    return out


def solve(cfg, inst, dtype):
    op = cm.operator(DT, N, Z_C, G, cfg, dtype)
    return [cm.solve(cfg, op, *(jnp.asarray(x, dtype) for x in i)) for i in inst]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="experiments/results/constrained_mpc_convergence.json")
    args = ap.parse_args()
    inst = instances()
    rows = []
    for q, rhos in ((1.0, (0.3, 1.0, 3.0, 10.0)), (0.0, (0.03, 0.1, 0.3, 1.0))):
        with jax.enable_x64(True):
            ref_cfg = cm.ConstrainedMPCConfig(zmp_weight=q, rho=rhos[1], iterations=3000)
            refs = [np.asarray(s.U[0]) for s in solve(ref_cfg, inst, jnp.float64)]
        print(f"\n# q = {q} ({'trajectory-free' if q == 0 else 'ZMP tracking'}), float32, cold")
        print("| rho | " + " | ".join(f"{n} it" for n in ITERS) + " |")
        print("|---|" + "---|" * len(ITERS))
        for rho in rhos:
            cells = []
            for n in ITERS:
                cfg = cm.ConstrainedMPCConfig(zmp_weight=q, rho=rho, iterations=n)
                sols = solve(cfg, inst, jnp.float32)
                err = max(
                    float(np.abs(np.asarray(s.U[0]) - r).max() / np.abs(r).max())
                    for s, r in zip(sols, refs, strict=True)
                )
                viol = max(float(s.violation) for s in sols)
                rows.append({"q": q, "rho": rho, "iterations": n, "u0_rel_err": err,
                             "violation_m": viol})  # fmt: skip
                cells.append(f"{err:.1e} / {viol * 1e3:.3f}")
            print(f"| {rho} | " + " | ".join(cells) + " |")
    print("\ncells: max relative error of the first jerk / max violation, mm")
    out = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()} {os.cpu_count()} cores, jax {jax.__version__} "
        f"{jax.default_backend()}",
        "states": STATES,
        "rows": rows,
    }
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
