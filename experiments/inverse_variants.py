"""Variants of the batched SPD inverse's Pallas kernel, timed alone on a GPU.

Reproduces no paper figure; a lever of issue 5 (2026-12-25, ninth session). The kernel
(:func:`jaxdmpc.gpu_inverse.batched_spd_inverse`) is compute-bound: its pivot loop extracts a
column by a masked sum and broadcasts it as a row. Two knobs of its code:

* ``unroll``: pivots a trip of the pivot loop (Pallas' Triton lowering unrolls nothing);
* ``row``: "column" (the column serves as the row: a layout conversion) or "reduce" (the
  row by a masked reduction of its own, in the row's layout).

Each variant at n = 40 the way the DMPC's refresh calls it (its mean diagonal and a diagonal
term given) and at n = 10, at ``--batch``: the best of ``--repeats`` calls, and the error
against numpy's float64 inverse (max over 256 matrices of ||X - X*||_max / ||X*||_max, random
SPD matrices of condition ~1e4). Prints a table, writes JSON, and writes the fastest n = 40
variant's settings as shell assignments to ``--best`` (for ``gpu_session.sh``)::

    python3 experiments/inverse_variants.py [--batch 524288] [--out FILE] [--best FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from gpu_inverse_bench import _best_time, _spd_batch  # noqa: E402

from jaxdmpc import gpu_inverse, linalg  # noqa: E402
from jaxdmpc.benchmarks.solver import machine  # noqa: E402

VARIANTS = [(u, r) for r in ("column", "reduce") for u in (1, 2, 4)]
CHECKED = 256


def _error(X, M, md, d):
    Xs, Ms, ms, ds = (np.asarray(a[:CHECKED], np.float64) for a in (X, M, md, d))
    n = Ms.shape[-1]
    R = 0.5 * (Ms + Ms.transpose(0, 2, 1)) + ds[:, :, None] * np.eye(n)
    ref = np.linalg.inv(R + linalg.JITTER * ms[:, None, None] * np.eye(n))
    err = np.abs(Xs - ref).max(axis=(1, 2)) / np.abs(ref).max(axis=(1, 2))
    return float(np.max(err)) if np.all(np.isfinite(err)) else float("inf")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=524288)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None)
    ap.add_argument("--best", default=None)
    a = ap.parse_args(argv)
    cpu = jax.default_backend() == "cpu"
    rows = []
    for n in (40, 10):
        M = _spd_batch(a.batch, n, seed=n)
        d = 1e-3 * jnp.ones((a.batch, n), jnp.float32)
        md = jnp.trace(M, axis1=1, axis2=2) / n + 1e-3
        for u, r in VARIANTS:
            f = jax.jit(
                lambda A, m, d, u=u, r=r: gpu_inverse.batched_spd_inverse(
                    A, linalg.JITTER, m, diag=d, unroll=u, row=r, interpret=cpu
                )
            )
            t = _best_time(f, (M, md, d), a.repeats)
            row = {
                "n": n,
                "batch": a.batch,
                "unroll": u,
                "row": r,
                "seconds": t,
                "ns_per_inverse": t / a.batch * 1e9,
                "max_rel_err_vs_float64": _error(f(M, md, d), M, md, d),
            }
            rows.append(row)
            print(
                f"n={n:3d} unroll={u} row={r:7s} {t * 1e3:8.3f} ms "
                f"{row['ns_per_inverse']:7.2f} ns/inverse err {row['max_rel_err_vs_float64']:.2e}",
                flush=True,
            )
    best = min((r for r in rows if r["n"] == 40), key=lambda r: r["seconds"])
    out = {"date": time.strftime("%Y-%m-%d"), "machine": machine(), "rows": rows, "best": best}
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    if a.best:
        with open(a.best, "w") as f:
            f.write(f"JAXDMPC_INVERSE_UNROLL={best['unroll']}\nJAXDMPC_INVERSE_ROW={best['row']}\n")
    return out


if __name__ == "__main__":
    main()
