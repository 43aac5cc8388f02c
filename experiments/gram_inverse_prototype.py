"""The inverse kernel forming the interior point's Newton matrix ``Hr + Grᵀ diag(w) Gr``
itself, from Hr, Gr and w, and writing only its inverse: its accuracy and ptxas' report.

Reproduces no paper figure; issue 5's next lever for the default closed loop (BENCHMARKS.md,
"The whole-body QP's SPD systems by the inverse kernel": in an interior-point iteration
XLA writes w * Gr, forms the matrix by a GEMM and the kernel reads it back, 66.3 + 25.2 KB
and a 20.6 KB write of the iteration's 273.6 KB a QP). Written first as a prototype kernel
of its own; that kernel is now the library's (``jaxdmpc.gpu_inverse.batched_spd_inverse``'s
``gram``: G loaded in chunks of ``gram_chunk`` rows, masked, each chunk's ``(w Gc)ᵀ Gc``
added to Hr in its 64 x 64 tile before the sweep), and this script measures that.

    python experiments/gram_inverse_prototype.py check
        the kernel in Pallas' interpreter against float64's inverse (random SPD problems of
        the QP's shapes), beside the kernel on the formed matrix
    PYTHONPATH=$PWD:$PWD/experiments /tmp/v11/bin/python experiments/gram_inverse_prototype.py \\
        ptxas base:4 gram:4:8 gram:4:16 gram:8:32 --out FILE
        compile-only H100 (``aot_h100``): ptxas' registers and spills of each variant
        (``base:WARPS`` the kernel on the formed matrix, ``gram:WARPS:CHUNK`` the Gram term)

Not timed on a GPU yet (``JAXDMPC_GRAM_IN_KERNEL=1`` turns it on in the library).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from jaxdmpc import gpu_inverse as gi  # noqa: E402
from jaxdmpc.linalg import JITTER  # noqa: E402

N, P, BATCH = 56, 92, 8192  # the Newton matrix's rows, Gr's rows, the closed loop's batch


def gram_inverse(H, G, w, md, *, interpret=False, warps=4, chunk=16):
    """Inverses of ``H + Gᵀ diag(w) G`` (symmetrised, Tikhonov ``JITTER * md``): H (B, n, n),
    G (B, p, n), w (B, p), md (B,): the library kernel's Gram term (it began here as a
    prototype, now ``gpu_inverse.batched_spd_inverse(..., gram=)``)."""
    return gi.batched_spd_inverse(H, JITTER, md, gram=(G, w), interpret=interpret,
                                  num_warps=warps, gram_chunk=chunk)  # fmt: skip


def problems(B: int, seed: int = 0):
    """(H, G, w, md, M) float32: random SPD H, G, positive w (the interior point's z/s spread
    over three decades), M = H + Gᵀ diag(w) G and its mean diagonal md."""
    rng = np.random.default_rng(seed)
    W = rng.standard_normal((B, N, N))
    H = W @ W.transpose(0, 2, 1) / N + 0.1 * np.eye(N)
    G = rng.standard_normal((B, P, N))
    w = 10.0 ** rng.uniform(-2.0, 1.0, (B, P))
    M = H + np.einsum("bpi,bp,bpj->bij", G, w, G)
    md = np.trace(M, axis1=1, axis2=2) / N
    return [a.astype(np.float32) for a in (H, G, w, md, M)]


def check(chunks=(8, 16, 32)) -> dict:
    H, G, w, md, M = problems(4)
    ref = np.linalg.inv(M.astype(np.float64))

    def rel(X):
        return float(np.max(np.abs(np.asarray(X, np.float64) - ref)) / np.max(np.abs(ref)))

    out = {"formed matrix, library kernel": rel(gi.batched_spd_inverse(
        jnp.asarray(M), JITTER, jnp.asarray(md), interpret=True))}  # fmt: skip
    for c in chunks:
        X = gram_inverse(*map(jnp.asarray, (H, G, w, md)), interpret=True, chunk=c)
        out[f"formed in the kernel, chunk {c}"] = rel(X)
    for k, v in out.items():
        print(f"{k}: max |X - inv64| / max |inv64| = {v:.2e}")
    return out


def _compile_one(variant: str) -> None:
    """In the subprocess: compile ``variant`` for the compile-only H100."""
    import aot_h100

    kind, warps, *rest = variant.split(":")
    shard = aot_h100.h100_sharding()

    def sd(shape):
        return jax.ShapeDtypeStruct(shape, jnp.float32, sharding=shard)

    if kind == "gram":
        fn = jax.jit(lambda H, G, w, md: gram_inverse(H, G, w, md, warps=int(warps),
                                                      chunk=int(rest[0])))  # fmt: skip
        aot_h100.compile_for_h100(fn, sd((BATCH, N, N)), sd((BATCH, P, N)), sd((BATCH, P)),
                                  sd((BATCH,)))  # fmt: skip
    else:
        fn = jax.jit(lambda M, md: gi.batched_spd_inverse(M, JITTER, md, num_warps=int(warps)))
        aot_h100.compile_for_h100(fn, sd((BATCH, N, N)), sd((BATCH,)))


def ptxas(variants) -> list[dict]:
    import aot_h100

    rows = []
    for v in variants:
        row = aot_h100.run_ptxas_report([sys.executable, __file__, "one", v], {"variant": v})
        keys = ("rc", "registers", "stack_frame_bytes", "spill_store_bytes", "spill_load_bytes")
        print(v, {k: row.get(k) for k in keys}, row.get("error", "")[-400:], flush=True)
        rows.append(row)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("check", "ptxas", "one"))
    ap.add_argument("variants", nargs="*", default=["base:4", "gram:4:8", "gram:4:16"])
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.what == "one":
        return _compile_one(a.variants[0])
    result = {"what": a.what, "jax": jax.__version__, "n": N, "p": P, "batch": BATCH,
              "rows": check() if a.what == "check" else ptxas(a.variants)}  # fmt: skip
    if a.out:
        with open(a.out, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main()
