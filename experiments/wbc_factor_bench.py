"""The whole-body QP's solvers batched on a GPU, by ``wbc.factor``: cuSOLVER's Cholesky against
the explicit inverse (the Pallas kernel of ``jaxdmpc.gpu_inverse``), in one process.

Reproduces no paper figure; issue 5's closed-loop lever. On an H100 at batch 8192 the default
whole-body QP (``wbc.solver = "nullspace"``, 12 interior-point iterations) ran the closed loop
at 0.213 of plain physics (BENCHMARKS.md, 2026-12-24), a batched Cholesky and four batched
triangular solves an iteration (cuSOLVER and XLA custom calls: the compile-only listing,
``experiments/aot_kernels.py --what wbc``); ``factor = "inverse"`` replaces them by one Pallas
program a matrix and products. This times both solvers at the QP's shapes (74 variables, 18
equalities, 92 inequality rows; the ADMM's 72 two-sided rows), on random strictly convex QPs
of those shapes (``tests/known_problems.random_qp``'s construction, inlined: no mujoco or
qpax needed), and prints how far each factor's solution is from the other's. The interior
point runs a third time with the inverse and its residuals formed each iteration
(``ipqp.solve_qp(residuals="formed")``, the form before 2026-12-25), the reference of the
tracked residuals' two products fewer an iteration.

    python experiments/wbc_factor_bench.py [--batch 8192] [--repeats 5] [--out FILE]

Needs only jax (and the Pallas kernel's Triton on a GPU); on the CPU ``"inverse"`` is the
sweep under ``vmap`` and ``"cholesky"`` batched LAPACK (the deadlock of
``jaxdmpc.batching``): run it on a GPU.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from jaxdmpc import admmqp, ipqp, linalg

N, M, P, ROWS = 74, 18, 92, 72  # the whole-body QP's sizes (wbc.n_constraints, n_admm_rows)
DISTINCT = 64  # distinct random QPs, tiled over the batch


def random_qps(count: int, seed: int = 0):
    """(Q, c, A, b, G, h, G x0) batches of strictly convex QPs with a strict interior at x0
    (a point of the equalities; G x0 for the ADMM's lower bounds)."""
    rng = np.random.default_rng(seed)
    out = [[] for _ in range(7)]
    for _ in range(count):
        W = rng.standard_normal((N, N))
        A, G, x0 = rng.standard_normal((M, N)), rng.standard_normal((P, N)), rng.standard_normal(N)
        parts = (W @ W.T / N + 0.1 * np.eye(N), rng.standard_normal(N), A, A @ x0, G,
                 G @ x0 + rng.uniform(0.1, 1.0, P), G @ x0)  # fmt: skip
        for k, a in enumerate(parts):
            out[k].append(a)
    return [np.stack(a).astype(np.float32) for a in out]


def time_fn(fn, args, repeats: int):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return out, first, best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=8192)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="experiments/results/wbc_factor_bench.json")
    a = ap.parse_args(argv)
    qp = random_qps(DISTINCT)
    reps = -(-a.batch // DISTINCT)
    dev = jax.devices()[0]
    batch = [jax.device_put(np.tile(x, (reps,) + (1,) * (x.ndim - 1))[: a.batch], dev) for x in qp]
    Q, c, A, b, G, h, gx0 = batch
    batch = batch[:6]
    # two-sided rows about x0, as the whole-body QP's torque limits: lo < G x0 < hi
    box = (Q, c, A, b, G[:, :ROWS], 2 * gx0[:, :ROWS] - h[:, :ROWS], h[:, :ROWS])
    # each solver: its program for (factor, residuals), its QPs, and the runs timed (the
    # interior point also with its residuals formed each iteration, ipqp.RESIDUALS)
    progs = {
        "interior point, 12 iterations": (
            lambda f, r: jax.jit(
                jax.vmap(lambda *q: ipqp.solve_qp(*q, iters=12, factor=f, residuals=r).x)
            ),
            batch,
            [("cholesky", "tracked"), ("inverse", "tracked"), ("inverse", "formed")],
        ),
        "ADMM, 40 iterations": (
            lambda f, r: jax.jit(
                jax.vmap(lambda *q: admmqp.solve_eq_box(*q, iters=40, factor=f).x)
            ),
            box,
            [("cholesky", None), ("inverse", None)],
        ),
    }
    result = {"device": dev.device_kind, "jax": jax.__version__, "batch": a.batch,
              "gram_in_kernel": linalg.gram_in_kernel(), "gpu_qr": linalg.gpu_qr_method(),
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "rows": []}  # fmt: skip
    print(f"# {dev.device_kind}, batch {a.batch}, best of {a.repeats} after a first call, "
          f"JAXDMPC_GRAM_IN_KERNEL={int(linalg.gram_in_kernel())}, "
          f"JAXDMPC_GPU_QR={linalg.gpu_qr_method()}")  # fmt: skip
    print("| solver | factor | ms per batched call | first call s | max |x - x_cholesky| |")
    print("|---|---|---|---|---|")
    for name, (make, args, runs) in progs.items():
        xs, ms = {}, {}
        for f, r in runs:
            x, first, best = time_fn(make(f, r), args, a.repeats)
            key = f if r in (None, "tracked") else f"{f}, {r} residuals"
            xs[key], ms[key] = np.asarray(x), 1e3 * best
            diff = float(np.max(np.abs(xs[key] - xs["cholesky"])))
            finite = bool(np.all(np.isfinite(xs[key])))
            row = {"solver": name, "factor": f, "ms": 1e3 * best, "first_call_s": first,
                   "max_abs_diff_vs_cholesky": diff, "finite": finite}  # fmt: skip
            if r is not None:
                row["residuals"] = r
            result["rows"].append(row)
            print(f"| {name} | {key} | {1e3 * best:.3f} | {first:.1f} | {diff:.1e}"
                  f"{'' if finite else ' (non-finite!)'} |", flush=True)  # fmt: skip
            with open(a.out, "w") as fh:
                json.dump(result, fh, indent=2)
        print(f"  {name}: cholesky / inverse = {ms['cholesky'] / ms['inverse']:.2f}x", flush=True)
        if "inverse, formed residuals" in ms:
            ratio = ms["inverse, formed residuals"] / ms["inverse"]
            print(f"  {name}: formed / tracked residuals = {ratio:.2f}x")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
