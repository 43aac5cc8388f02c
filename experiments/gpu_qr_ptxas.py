"""ptxas' registers and spills of the batched Householder QR kernel (``jaxdmpc.gpu_qr``) for
the compile-only H100, at the whole-body QP's 74 x 18 and a few warp counts.

Reproduces no paper figure; issue 5's closed-loop lever (the null space's QR as one Triton
program a matrix). Run with the GPU machine's jax (``/tmp/v11``, see ``aot_h100.py``):

    PYTHONPATH=$PWD:$PWD/experiments /tmp/v11/bin/python experiments/gpu_qr_ptxas.py \
        [4 8 16] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp

from jaxdmpc import gpu_qr

N, M, BATCH = 74, 18, 8192


def _compile_one(warps: int) -> None:
    """In the subprocess: compile the kernel at ``warps`` for the compile-only H100."""
    import aot_h100

    sd = jax.ShapeDtypeStruct((BATCH, N, M), jnp.float32, sharding=aot_h100.h100_sharding())
    fn = jax.jit(lambda A: gpu_qr.batched_householder_qr(A, num_warps=warps))
    aot_h100.compile_for_h100(fn, sd)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("warps", nargs="*", type=int, default=[4, 8, 16])
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.one:
        return _compile_one(a.warps[0])
    import aot_h100

    rows = []
    for w in a.warps:
        row = aot_h100.run_ptxas_report([sys.executable, __file__, "--one", str(w)], {"warps": w})
        keys = ("rc", "registers", "stack_frame_bytes", "spill_store_bytes", "spill_load_bytes")
        print(w, {k: row.get(k) for k in keys}, row.get("error", "")[-400:], flush=True)
        rows.append(row)
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"jax": jax.__version__, "n": N, "m": M, "rows": rows}, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
