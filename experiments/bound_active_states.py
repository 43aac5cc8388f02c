"""Where constraint (2) binds: the two bound-active states of tests/test_dmpc.py, solved.

Reproduces no paper figure. Builds exactly the states of
``test_distributed_matches_centralized_where_constraint_2_binds``
(:func:`jaxdmpc.benchmarks.states.bound_active_problems`: ``falling``, ``dropping``) and
solves each in float32 with the default ADMM scheme (max_iter large enough to stop by the
tolerances, and the default max_iter 50) and with the paper's dual scheme (``scheme="dual"``,
dual_step 1.0 and 0.5, max_iter 300), against the centralized solve of (11a) (float64, as the
test's reference, and float32). Per run: iterations, converged flag, objective (the solver's
float32 one, and (11a) re-evaluated in float64 at the returned jerks), gap to the
centralized float64 objective, final consensus residuals from the returned state (as the
test's ``_consensus``), the smallest max(res_u, res_v) over the iterations, the DMPC's
``outside_cone`` flag, and min z'' - lb of the returned plan.

    python experiments/bound_active_states.py [--max-iter-admm 400] [--max-iter-dual 300]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from provenance import provenance

import jaxdmpc as jd
from jaxdmpc import centralized
from jaxdmpc import objectives as obj
from jaxdmpc.benchmarks.states import bound_active_problems


def _consensus(cfg, sol):
    s, n = sol.state, cfg.n_couple
    ru = np.linalg.norm(np.asarray(s.Phi[:n] - s.U[:n])) / np.linalg.norm(np.asarray(s.U[:n]))
    rv = np.linalg.norm(np.asarray(s.Theta[:n] - s.V[:n])) / np.linalg.norm(np.asarray(s.V[:n]))
    return float(ru), float(rv)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-iter-admm", type=int, default=400)
    ap.add_argument("--max-iter-dual", type=int, default=300)
    ap.add_argument("--out", default="experiments/results/bound_active_states.json")
    args = ap.parse_args(argv)
    t_start = time.time()
    base = jd.DMPCConfig()
    runs = [
        ("admm", f"max_iter={args.max_iter_admm}", dict(max_iter=args.max_iter_admm)),
        ("admm", "max_iter=50 (default)", dict(max_iter=50)),
        (
            "dual",
            f"dual_step=1.0 max_iter={args.max_iter_dual}",
            dict(scheme="dual", dual_step=1.0, max_iter=args.max_iter_dual),
        ),
        (
            "dual",
            f"dual_step=0.5 max_iter={args.max_iter_dual}",
            dict(scheme="dual", dual_step=0.5, max_iter=args.max_iter_dual),
        ),
    ]
    with jax.enable_x64(True):
        p64 = bound_active_problems(base, jnp.float64)
        refs = {}
        for name, p in p64.items():
            r = centralized.solve_jit(base, p, "11a", 200)
            refs[name] = {
                "cost": float(r.cost),
                "iterations": int(r.iterations),
                "converged": bool(r.converged),
            }
    p32 = bound_active_problems(base)
    lb = float(-p32["falling"].weights.gravity + base.accel_margin)
    rows = []
    for name, p in p32.items():
        opt = refs[name]["cost"]
        t0 = time.time()
        c32 = centralized.solve_jit(base, p, "11a", 200)
        rows.append(
            {
                "state": name,
                "solver": "centralized float32",
                "setting": "max_iter=200",
                "iterations": int(c32.iterations),
                "converged": bool(c32.converged),
                "cost": float(c32.cost),
                "rel_gap": (float(c32.cost) - opt) / opt,
                "seconds": time.time() - t0,
            }
        )
        for scheme, setting, over in runs:
            cfg = dataclasses.replace(base, **over)
            t0 = time.time()
            sol = jd.solve_jit(cfg, p)
            it = int(sol.iterations)
            dt_s = time.time() - t0
            ru, rv = _consensus(cfg, sol)
            gs = np.asarray(sol.log.G_s)[:it]
            bad = np.flatnonzero(~np.isfinite(gs))
            first_inf = int(bad[0]) + 1 if bad.size else None
            res = np.maximum(np.asarray(sol.log.res_u), np.asarray(sol.log.res_v))
            acc = np.asarray(jd.preview.preview(p.z0, sol.V, cfg.dt).acc)
            with jax.enable_x64(True):
                c64 = float(
                    obj.cost_11a(
                        cfg,
                        p64[name],
                        jnp.asarray(np.asarray(sol.U), jnp.float64),
                        jnp.asarray(np.asarray(sol.V), jnp.float64),
                    )
                )
            rows.append(
                {
                    "state": name,
                    "solver": f"DMPC {scheme} float32",
                    "setting": setting,
                    "iterations": it,
                    "converged": bool(sol.flags.converged),
                    "cost": float(sol.cost),
                    "cost_f64_at_solution": c64,
                    "rel_gap": (float(sol.cost) - opt) / opt,
                    "rel_gap_f64": (c64 - opt) / opt,
                    "res_u": ru,
                    "res_v": rv,
                    "min_over_iterations_max_res": float(res[:it].min()) if it else None,
                    "min_over_iterations_res_u": float(np.asarray(sol.log.res_u)[:it].min()),
                    "min_over_iterations_res_v": float(np.asarray(sol.log.res_v)[:it].min()),
                    "min_res_iterations_100_on": float(res[100:it].min()) if it > 100 else None,
                    "first_iteration_nonfinite_G_s": first_inf,
                    "max_res_last_50_iterations": float(res[max(0, it - 50) : it].max())
                    if it
                    else None,
                    "outside_cone": bool(sol.flags.outside_cone),
                    "measured_outside_cone": bool(sol.flags.measured_outside_cone),
                    "nonfinite": bool(sol.flags.nonfinite),
                    "line_search_failed": bool(sol.flags.line_search_failed),
                    "min_acc_minus_lb": float(acc.min() - lb),
                    "seconds_incl_compile": dt_s,
                }
            )
            r = rows[-1]
            print(
                f"{name:9s} {scheme:4s} {setting:28s} it {it:4d} conv {r['converged']!s:5s} "
                f"cost {r['cost']:.4f} gap {r['rel_gap']:+.2e} res {max(ru, rv):.2e} "
                f"cone-out {r['outside_cone']!s:5s}",
                flush=True,
            )
    print()
    hdr = (
        f"{'state':9s} {'solver':22s} {'setting':28s} {'iter':>5s} {'conv':>5s} "
        f"{'objective':>11s} {'rel gap':>9s} {'res_u':>9s} {'res_v':>9s} {'out cone':>8s}"
    )
    print(hdr)
    for name in p32:
        print(
            f"{name:9s} {'centralized float64':22s} {'max_iter=200':28s} "
            f"{refs[name]['iterations']:5d} {refs[name]['converged']!s:>5s} "
            f"{refs[name]['cost']:11.4f}"
        )
        for r in rows:
            if r["state"] != name:
                continue
            tail = (
                f"{r['res_u']:9.2e} {r['res_v']:9.2e} {r['outside_cone']!s:>8s}"
                if "res_u" in r
                else ""
            )
            print(
                f"{name:9s} {r['solver']:22s} {r['setting']:28s} {r['iterations']:5d} "
                f"{r['converged']!s:>5s} {r['cost']:11.4f} {r['rel_gap']:+9.2e} {tail}"
            )
    out = {
        **provenance(),
        "accel_lower_bound": lb,
        "centralized_float64": refs,
        "rows": rows,
        "wall_seconds": time.time() - t_start,
    }
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print("wrote", args.out, f"({out['wall_seconds']:.0f} s)")


if __name__ == "__main__":
    main()
