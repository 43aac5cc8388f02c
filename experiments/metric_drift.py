"""How far the balance metric moves between two refreshes: could a refresh update the last
inverse (Newton-Schulz) instead of factorising again?

Reproduces no paper figure; a question of issue 5's profile (the batched Cholesky
factorisations and triangular solves of the metric refreshes took 32 % of a pass's kernel
time on an H100). A Newton-Schulz step X <- X (2I - M X) is two matrix products and squares
the residual R = I - M X; it converges from the last refresh's inverse X only where the
spectral norm of R is below 1. For random pushed states this solves to the first refreshes
(iterations 0, 3 and 6 of the default metric period 3), forms the balance metric's A (with
ADMM's coupling) and its Schur complement S there in float64, and prints the percentiles of
||I - M_new X_old|| (Frobenius and spectral) for M = A and M = S, with the fraction of
instances at or above 1 (where the update diverges)::

    python3 experiments/metric_drift.py [--batch 512] [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import jax
import numpy as np

import jaxdmpc as jd
from jaxdmpc import dual_decomposition as dd
from jaxdmpc import preconditioning as pc
from jaxdmpc.batching import chunked_vmap, default_chunk
from jaxdmpc.benchmarks.states import random_pushed_problems
from jaxdmpc.preview import preview_many


def balance_blocks_at(cfg, p, s):
    """(A, (B_x, B_y), C) of the balance metric at state ``s``, coupling included."""
    c, z = preview_many(((p.c0, s.U), (p.z0, s.Theta)), cfg.dt, cfg.preview_method)
    A, Bs, C = pc.balance_blocks(cfg, p, c, z, pc.height_tracking_hessian(cfg, p))
    if cfg.scheme == "admm":
        A = A + pc._couple(cfg.n_b, cfg.n_couple, s.rho, A.dtype)
        C = C + pc._couple(cfg.n_b, cfg.n_couple, s.rho, A.dtype)
    return A, Bs, C


def schur64(A, Bs, C):
    """A and S = C - sum B^T A^-1 B in float64, batched."""
    A, C = (np.asarray(x, np.float64) for x in (A, C))
    iA = np.linalg.inv(A)
    S = C - sum(
        np.einsum("bji,bjk->bik", b, iA @ b) for b in (np.asarray(x, np.float64) for x in Bs)
    )
    return A, S


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--out", default="experiments/results/metric_drift.json")
    args = ap.parse_args(argv)
    cfg = jd.DMPCConfig()
    batch = random_pushed_problems(cfg, args.batch, seed=1)
    period, chunk = cfg.metric_period, default_chunk()
    at = [0, period, 2 * period]
    states = {0: jax.vmap(lambda p: dd.init_state(cfg, p))(batch)}
    for k in at[1:]:
        c = dataclasses.replace(cfg, max_iter=k)
        states[k] = jax.jit(chunked_vmap(lambda p, c=c: dd.solve(c, p).state, chunk))(batch)
    blocks = jax.jit(chunked_vmap(lambda ps: balance_blocks_at(cfg, *ps), chunk))
    mats = {k: schur64(*blocks((batch, states[k]))) for k in at}
    eye = np.eye(cfg.n_b)
    rows = []
    print(f"# {jax.devices()[0].device_kind}, {args.batch} random pushed states (seed 1)")
    print("| refresh | M | ||R||_F p50 / p90 / p99 / max | ||R||_2 p50 / p90 / p99 / max | >= 1 |")
    print("|---|---|---|---|---|")
    for a, b in zip(at[:-1], at[1:], strict=True):
        for i, name in enumerate(("A", "S")):
            R = eye - mats[b][i] @ np.linalg.inv(mats[a][i])
            fro, two = np.linalg.norm(R, axis=(1, 2)), np.linalg.norm(R, 2, axis=(1, 2))
            pf, p2 = (np.percentile(x, [50, 90, 99, 100]).tolist() for x in (fro, two))
            row = {"from": a, "to": b, "matrix": name, "fro": pf, "two": p2,
                   "diverging": float(np.mean(two >= 1))}  # fmt: skip
            rows.append(row)
            print(f"| {a} -> {b} | {name} | {' / '.join(f'{v:.3g}' for v in pf)} "
                  f"| {' / '.join(f'{v:.3g}' for v in p2)} | {row['diverging']:.3f} |")  # fmt: skip
    with open(args.out, "w") as f:
        json.dump({"device": jax.devices()[0].device_kind, "batch": args.batch,
                   "percentiles": [50, 90, 99, 100], "rows": rows}, f, indent=2)  # fmt: skip
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
