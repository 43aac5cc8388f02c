"""The batched SPD inverse on a GPU: the Pallas sweep (jaxdmpc.gpu_inverse) against cuSOLVER.

Reproduces no paper figure; a lever of issue 5. Two parts, on whatever device JAX sees (the
GPU machine's H100 or H200; on the CPU the "cusolver" rows are LAPACK's and the Pallas rows
Pallas' interpreter, so run it there with a small ``--batch`` only):

1. Speed and accuracy of the inverse alone, n = 40 (the balance metric's A and S) and n = 10
   (the slippage metric's), at ``--batch``: cuSOLVER's path (batched Cholesky, NaN select,
   triangular solve, product: ``JAXDMPC_GPU_INVERSE=cusolver``) and the kernel at 1, 2, 4 and
   8 warps a program; each time the best of ``--repeats`` calls; the error against numpy's
   float64 inverse of the same regularised matrix (max over 256 matrices of ||X - X*||_max /
   ||X*||_max) on random SPD matrices of condition ~1e4.
2. The DMPC's metrics at the bench's first guesses (``random_pushed_problems(cfg, B,
   seed=B)``, B = ``--metric-batch``) by both paths: the relative difference of A^-1 and
   S^-1 per instance (median, 99th percentile, max) and how many are non-finite.

Prints a table, writes JSON::

    python3 experiments/gpu_inverse_bench.py [--batch 524288] [--metric-batch 65536]
        [--repeats 5] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxdmpc import dual_decomposition as dd
from jaxdmpc import gpu_inverse, linalg
from jaxdmpc import preconditioning as pc
from jaxdmpc.benchmarks.solver import machine
from jaxdmpc.benchmarks.states import random_pushed_problems
from jaxdmpc.problem import DMPCConfig

WARPS = (1, 2, 4, 8)
CHECKED = 256  # matrices checked against float64
CPU = jax.default_backend() == "cpu"  # Pallas only interpreted there (a smoke test)


def _with_method(method: str, build):
    """``build()`` traced with JAXDMPC_GPU_INVERSE = ``method`` (read at trace time)."""
    old = os.environ.get(linalg.GPU_INVERSE_ENV)
    os.environ[linalg.GPU_INVERSE_ENV] = method
    try:
        return build()
    finally:
        if old is None:
            os.environ.pop(linalg.GPU_INVERSE_ENV)
        else:
            os.environ[linalg.GPU_INVERSE_ENV] = old


def _best_time(f, args, repeats):
    jax.block_until_ready(f(*args))  # compile and warm
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def _spd_batch(B: int, n: int, seed: int):
    """B SPD float32 matrices G G^T / n + 1e-4 I (condition ~1e4), made on the device."""
    key = jax.random.PRNGKey(seed)
    G = jax.random.normal(key, (B, n, n), jnp.float32)
    M = jnp.einsum("bij,bkj->bik", G, G, precision="highest") / n
    return M + 1e-4 * jnp.eye(n, dtype=jnp.float32)


def _error(X, M, md):
    Xs, Ms, ms = (np.asarray(a[:CHECKED], np.float64) for a in (X, M, md))
    n = Ms.shape[-1]
    sym = 0.5 * (Ms + Ms.transpose(0, 2, 1))
    ref = np.linalg.inv(sym + linalg.JITTER * ms[:, None, None] * np.eye(n))
    err = np.abs(Xs - ref).max(axis=(1, 2)) / np.abs(ref).max(axis=(1, 2))
    return float(np.nanmax(err)) if np.all(np.isfinite(err)) else float("inf")


def inverse_rows(B: int, repeats: int) -> list[dict]:
    rows = []
    for n in (40, 10):
        M = _spd_batch(B, n, seed=n)
        md = jnp.trace(M, axis1=1, axis2=2) / n
        f = jax.jit(jax.vmap(lambda A, m: linalg.spd_inverse(A, linalg.JITTER, m)))
        cus = _with_method("cusolver", lambda f=f, M=M, md=md: f.lower(M, md).compile())
        variants = [("cusolver", cus)] + [
            (
                f"pallas:{w}",
                jax.jit(
                    lambda A, m, w=w: gpu_inverse.batched_spd_inverse(
                        A, linalg.JITTER, m, num_warps=w, interpret=CPU
                    )
                ),
            )
            for w in WARPS
        ]
        base = None
        for name, f in variants:
            t = _best_time(f, (M, md), repeats)
            base = t if base is None else base
            row = {
                "n": n,
                "batch": B,
                "method": name,
                "seconds": t,
                "inverses_per_s": B / t,
                "GB_per_s_min_traffic": 2 * B * n * n * 4 / t / 1e9,
                "speedup_vs_cusolver": base / t,
                "max_rel_err_vs_float64": _error(f(M, md), M, md),
            }
            rows.append(row)
            print(
                f"n={n:3d} {name:10s} {t * 1e3:9.3f} ms  {B / t:10.3e} inv/s  "
                f"x{base / t:5.2f}  err {row['max_rel_err_vs_float64']:.2e}",
                flush=True,
            )
    return rows


def metric_rows(B: int) -> dict:
    cfg = DMPCConfig()
    batch = random_pushed_problems(cfg, B, seed=B)

    def metrics():
        def one(p):
            s = dd.init_state(cfg, p)
            return dd._metrics_at(cfg, p, s, pc.height_tracking_hessian(cfg, p))

        return jax.jit(jax.vmap(one)).lower(batch).compile()  # traced under the method

    methods = ("cusolver", "pallas")
    got = {m: jax.block_until_ready(_with_method(m, metrics)(batch)) for m in methods}
    out = {"batch": B}
    for field in ("iA", "iS", "iP", "iV"):
        a, b = (np.asarray(getattr(got[m], field), np.float64) for m in ("cusolver", "pallas"))
        fin = np.isfinite(a).all(axis=(1, 2)) & np.isfinite(b).all(axis=(1, 2))
        den = np.maximum(np.abs(a).max(axis=(1, 2)), 1e-30)
        rel = np.abs(a - b).max(axis=(1, 2))[fin] / den[fin]
        out[field] = {
            "nonfinite_cusolver": int((~np.isfinite(a).all(axis=(1, 2))).sum()),
            "nonfinite_pallas": int((~np.isfinite(b).all(axis=(1, 2))).sum()),
            "rel_diff_median": float(np.median(rel)),
            "rel_diff_p99": float(np.percentile(rel, 99)),
            "rel_diff_max": float(rel.max()),
        }
        print(f"metrics {field}: {out[field]}", flush=True)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=524288)
    ap.add_argument("--metric-batch", type=int, default=65536)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="experiments/results/gpu_inverse_bench.json")
    a = ap.parse_args()
    res = {
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "inverse": inverse_rows(a.batch, a.repeats),
        "metrics": metric_rows(a.metric_batch),
    }
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(res, f, indent=1)
    print("wrote", a.out)


if __name__ == "__main__":
    main()
