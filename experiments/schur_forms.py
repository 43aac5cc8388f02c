"""The balance metric's Schur complement S in float32, two ways, against float64.

Reproduces no paper figure; it backs ``preconditioning._balance_parts``' form of S (2026-12-25,
ninth session, BENCHMARKS.md "The Schur complement without a subtraction"). With J' and K'
the balance residual's Jacobians scaled by sqrt(2 omega_b) and A = J'^T J' + D:

* ``subtraction``: S = C - sum_ax B_ax^T A^-1 B_ax, C = H_z + sum K'^T K', B = J'^T K' (the
  library's form before);
* ``woodbury``: S = H_z + sum_ax K'_ax^T N^-1 K'_ax, N = I + J' D^-1 J'^T (the library's
  now, :func:`jaxdmpc.preconditioning.balance_schur`), a sum of positive semi-definite terms.

Both are evaluated in float32 at random pushed states' first guesses (and at the bound-active
states of ``bound_active_problems``), and compared with S in float64 (from float64 previews
of the same state; there the two forms agree to 1e-14). Reported: ||S32 - S64||_F /
||S64||_F, and the error of S32^-1 applied to random vectors against S64^-1 (what a direction
reads), S32 inverted by the library's unguarded CPU sweep for both forms (NaN: a pivot that
is not positive; the library's guarded inverse retries with a larger Tikhonov term). CPU
only (numpy float64 reference)::

    python experiments/schur_forms.py --states 64 --out experiments/results/schur_forms_cpu.json
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxdmpc import dual_decomposition as dd
from jaxdmpc import linalg
from jaxdmpc import preconditioning as pc
from jaxdmpc.benchmarks.states import bound_active_problems, random_pushed_problems
from jaxdmpc.preview import condensed_maps, preview_many
from jaxdmpc.problem import DMPCConfig


def _subtraction(cfg, jac, Hz, omega_b, omega_u, rho, dtype):
    """S = C - sum B^T A^-1 B in ``dtype`` (A's inverse by numpy in float64, by the
    library's float32 sweep in float32), A with the library's Tikhonov term (JITTER of its
    mean diagonal: 2-5 % of 2 omega_u, so it shapes S), S without its own."""
    nb, n = cfg.n_b, cfg.n_couple
    m = condensed_maps(cfg.dt, nb)
    Pp, Pa = (np.asarray(x, dtype) for x in (m.u_pos, m.u_acc))
    a, b, kx, ky, ex, ey = np.asarray(jac, dtype)
    s = dtype(np.sqrt(2 * omega_b))
    J = s * (a[:, None] * Pp + b[:, None] * Pa)
    K = [s * (k[:, None] * Pa + e[:, None] * Pp) for k, e in ((kx, ex), (ky, ey))]
    couple = np.where(np.arange(nb) < n, rho, 0.0).astype(dtype)
    A = J.T @ J + np.diag(dtype(2 * omega_u) + couple)
    A = A + dtype(linalg.JITTER * np.trace(A) / nb) * np.eye(nb, dtype=dtype)
    iA = _inverse(A, dtype)
    C = np.asarray(Hz, dtype) + sum(k.T @ k for k in K) + np.diag(couple)
    return C - sum((J.T @ k).T @ (iA @ (J.T @ k)) for k in K)


def _inverse(M, dtype):
    if dtype == np.float64:
        return np.linalg.inv(M)
    return np.asarray(linalg.sweep_inverse(jnp.asarray(M, jnp.float32), 0.0), np.float32)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=64, help="random pushed states (seed 3)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    cfg = DMPCConfig()
    nb = cfg.n_b
    probs = random_pushed_problems(cfg, a.states, seed=3)
    cases = [("pushed", jax.tree.map(lambda x, i=i: x[i], probs)) for i in range(a.states)]
    cases += list(bound_active_problems(cfg).items())
    rng = np.random.default_rng(0)
    g = rng.standard_normal((nb, 8))
    rows = []
    for name, p in cases:
        s = dd.init_state(cfg, p)
        c_b, z_b = preview_many(((p.c0, s.U), (p.z0, s.Theta)), cfg.dt, cfg.preview_method)
        Hz = pc.height_tracking_hessian(cfg, p)
        w = p.weights
        jac = np.asarray(pc.balance_jacobian_diagonals(cfg, p, c_b, z_b), np.float64)
        args = (np.asarray(Hz, np.float64), float(w.omega_b), float(w.omega_u), float(s.rho))
        sub32 = _subtraction(cfg, jac, *args, np.float32)
        # the library's float32 S (its Tikhonov terms on A and N are 1e-7 of a mean
        # diagonal and 0: below float32's resolution of S)
        wood32 = np.asarray(pc.balance_schur(cfg, p, c_b, z_b, s.rho, Hz)[3], np.float64)
        with jax.enable_x64(True):
            p64 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), p)
            s64 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), s)
            c64, z64 = preview_many(((p64.c0, s64.U), (p64.z0, s64.Theta)), cfg.dt, "dense")
            H64 = pc.height_tracking_hessian(cfg, p64)
            wood64 = np.asarray(pc.balance_schur(cfg, p64, c64, z64, s64.rho, H64)[3])
            jac64 = np.asarray(pc.balance_jacobian_diagonals(cfg, p64, c64, z64))
            S64 = _subtraction(cfg, jac64, np.asarray(H64), *args[1:], np.float64)
        ref = S64
        iref = np.linalg.solve(ref, g)

        def err(S, ref=ref, iref=iref):
            iS = _inverse(np.asarray(S, np.float32), np.float32).astype(np.float64)
            return (
                float(np.linalg.norm(S - ref) / np.linalg.norm(ref)),
                float(np.linalg.norm(iS @ g - iref) / np.linalg.norm(iref)),
            )

        rows.append({
            "state": name,
            "cond_S": float(np.linalg.cond(ref)),
            "float64_forms": float(np.linalg.norm(wood64 - ref) / np.linalg.norm(ref)),
            "subtraction": err(sub32),
            "woodbury": err(wood32),
        })  # fmt: skip
    pushed = [r for r in rows if r["state"] == "pushed"]

    def stats(key, j):
        x = np.array([r[key][j] for r in pushed])
        return {"median": float(np.median(x)), "max": float(np.max(x))}

    summary = {
        "date": time.strftime("%Y-%m-%d"),
        "states": a.states,
        "S_rel_error": {k: stats(k, 0) for k in ("subtraction", "woodbury")},
        "inverse_applied_rel_error": {k: stats(k, 1) for k in ("subtraction", "woodbury")},
        "float64_forms_max": max(r["float64_forms"] for r in pushed),
        "cond_S_median": float(np.median([r["cond_S"] for r in pushed])),
        "bound_active": [r for r in rows if r["state"] != "pushed"],
    }
    print(f"{a.states} random pushed states at their first guess (float32 against float64):")
    head = ("||dS||/||S|| median", "max", "|dS^-1 g| median", "max")
    print(f"{'':12s} {head[0]:>20s} {head[1]:>9s} {head[2]:>17s} {head[3]:>9s}")
    for k in ("subtraction", "woodbury"):
        e, i = summary["S_rel_error"][k], summary["inverse_applied_rel_error"][k]
        print(f"{k:12s} {e['median']:20.2e} {e['max']:9.2e} {i['median']:17.2e} {i['max']:9.2e}")
    print(f"float64 forms differ by at most {summary['float64_forms_max']:.1e}; "
          f"cond S median {summary['cond_S_median']:.2e}")  # fmt: skip
    for r in summary["bound_active"]:
        sub, wood = r["subtraction"], r["woodbury"]
        print(f"{r['state']:12s} cond S {r['cond_S']:.1e}: subtraction {sub[0]:.1e} / "
              f"{sub[1]:.1e}, woodbury {wood[0]:.1e} / {wood[1]:.1e}")  # fmt: skip
    if a.out:
        with open(a.out, "w") as f:
            json.dump(summary, f, indent=1)
    return summary


if __name__ == "__main__":
    main()
