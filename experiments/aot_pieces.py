"""Compile pieces of the fused DMPC kernel, each as a Pallas kernel of its own, for an H100 on
a machine without a GPU, and read ptxas' report on each: which part of the kernel holds the
state that spills (BENCHMARKS.md, "The fused kernel", its fourth session of 2026-12-18).

Why. ``experiments/aot_h100.py`` reports the whole kernel, and ptxas gives one stack frame for
a kernel: the largest working set anywhere in it. A piece compiled alone shows its own. Each
piece reads its tiles from the kernel's inputs (one instance a program, as in the kernel) and
writes what it computes, so nothing is dead code. The pieces call :mod:`jaxdmpc.fused`'s own
tile functions; ``--dot`` picks their matrix products' precision (a key of
``fused.DOT_PRECISIONS``).

Setup as in ``experiments/aot_h100.py`` (its venv with ``jax[cuda12]==0.11.2``)::

    PYTHONPATH=$PWD /tmp/v11/bin/python experiments/aot_pieces.py --dot tf32x3 \\
        --pieces dot metrics iterate --out experiments/results/aot_pieces.json

Each piece compiles in a subprocess (a few seconds; ``metrics`` and ``iterate`` about 30 s).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import aot_h100  # noqa: E402  (this folder's script: the H100 target, ptxas' report)

# piece -> what it computes, one instance a program
PIECES = {
    "dot": "one 64 x 64 x 64 matrix product (fused._mm)",
    "dot3": "two chained 64 x 64 x 64 products",
    "sym_inverse": "fused._sym_inverse of a 64 x 64 tile (40 pivots)",
    "sym_inverse_guarded": "fused._sym_inverse_guarded of a 64 x 64 tile",
    "height_hessian": "fused._height_hessian from fused._height_grams in the kernel (three "
    "products; solve_batch forms the Gram tiles outside it since 2026-12-18)",
    "metrics": "fused._metrics: the metric refresh, every metric_period iterations",
    "balance_cost": "fused._G_balance (the balance objective)",
    "balance_grad": "the balance objective's gradient (jax.grad through the tiles)",
    "balance_direction": "fused._balance_direction (scaled direction, two-metric step)",
    "balance_step": "one projected step of the balance block with its line search",
    "iterate": "fused._iterate: one dual iteration (both blocks, multipliers)",
    "iterate_loop": "three fused._iterate in a fori_loop (as between two refreshes)",
    "iterate_loop_reloaded": "iterate_loop with the metric blocks loaded from memory in the "
    "loop's body (as from a scratch buffer), not held through it",
}
MATRIX_OUT = ("dot", "dot3", "sym_inverse", "sym_inverse_guarded", "height_hessian", "metrics")


def _compile_one(piece: str, dot: str, warps: int, batch: int) -> None:
    """In the subprocess: build the piece as a pallas_call and compile it for an H100."""
    import jax
    import jax.numpy as jnp
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    from jaxdmpc import fused as F
    from jaxdmpc.problem import DMPCConfig

    cfg = DMPCConfig()
    PB, PS, f32 = F.pad_size(cfg.n_b), F.pad_size(cfg.n_s), jnp.float32
    PC = min(PB, PS)
    shapes = {
        "scal": (F.N_SCALARS,), "zmp": (PB, 2), "zref": (PB, 4), "U": (PB, 2), "T": (PB,),
        "F": (PS, 2), "V": (PS,), "phi": (PC, 2), "theta": (PC,),
        **{f"M{i}": (PB, PB) for i in range(6)}, "m0": (PS, PS), "m1": (PS, PS),
    }  # fmt: skip
    names = list(shapes)
    outs = [f"M{i}" for i in range(6)] + ["m0", "m1"] if piece in MATRIX_OUT else list("UTFV")

    def metrics_of(t):
        return F._Metrics(
            t["M0"], (t["M1"], t["M2"]), (t["M3"], t["M4"]), t["M5"], t["m0"], t["m1"]
        )

    def body(t, refs):
        ctx = F._ctx(cfg, f32, F.DOT_PRECISIONS[dot])
        q = F._unpack(t["scal"], t["zmp"], t["zref"])
        rho = jnp.float32(1.0)
        s = F._State(t["U"], t["T"], t["F"], t["V"], t["phi"], t["theta"], rho)
        mt = metrics_of(t)
        lb = -q.g + cfg.accel_margin
        res = dict(t)
        if piece == "dot":
            res["M0"] = F._mm(ctx, t["M0"], t["M1"])
        elif piece == "dot3":
            res["M0"] = F._mm(ctx, F._mm(ctx, t["M0"], t["M1"]), t["M2"])
        elif piece == "sym_inverse":
            res["M0"] = F._sym_inverse(ctx.gb, t["M0"], cfg.n_b)
        elif piece == "sym_inverse_guarded":
            res["M0"] = F._sym_inverse_guarded(ctx.gb, t["M0"], cfg.n_b)
        elif piece == "height_hessian":
            res["M0"] = F._height_hessian(q, F._height_grams(ctx))
        elif piece == "metrics":
            m = F._metrics(ctx, q, t["M5"], s.U, s.T, s.F, s.V, rho)
            res.update(M0=m.iA, M1=m.AiB[0], M2=m.AiB[1], M3=m.B[0], M4=m.B[1], M5=m.iS)
            res.update(m0=m.iP, m1=m.iV)
        elif piece == "balance_cost":
            res["T"] = s.T * F._G_balance(ctx, q, s.U, s.T)
        elif piece == "balance_grad":
            res["U"], res["T"] = jax.grad(lambda U, T: F._G_balance(ctx, q, U, T), argnums=(0, 1))(
                s.U, s.T
            )
        elif piece == "balance_direction":
            res["U"], res["T"] = F._balance_direction(ctx, mt, q, s.T, s.U, s.T, lb)
        elif piece == "balance_step":
            proj = lambda V: F._project(ctx, ctx.gb, q.z0[2], V, ctx.n_b, lb)  # noqa: E731
            dirn = lambda gU, gT: F._balance_direction(ctx, mt, q, s.T, gU, gT, lb)  # noqa: E731
            cost = lambda U, T: F._G_balance(ctx, q, U, T)  # noqa: E731
            res["U"], res["T"] = F._step(cfg, cost, s.U, s.T, dirn, proj).x
        elif piece == "iterate":
            n = F._iterate(cfg, ctx, q, mt, s)[0]
            res.update(U=n.U, T=n.T, F=n.F, V=n.V)
        elif piece == "iterate_loop":
            n = jax.lax.fori_loop(0, 3, lambda _, x: F._iterate(cfg, ctx, q, mt, x)[0], s)
            res.update(U=n.U, T=n.T, F=n.F, V=n.V)
        elif piece == "iterate_loop_reloaded":

            def it(_, x):
                m = metrics_of({n: refs[n][0] for n in ("M0", "M1", "M2", "M3", "M4", "M5")}
                               | {"m0": refs["m0"][0], "m1": refs["m1"][0]})  # fmt: skip
                return F._iterate(cfg, ctx, q, m, x)[0]

            n = jax.lax.fori_loop(0, 3, it, s)
            res.update(U=n.U, T=n.T, F=n.F, V=n.V)
        return res

    def spec(shape):
        return pl.BlockSpec((1,) + shape, lambda i: (i,) + (0,) * len(shape))

    def kernel(*refs):
        by_name = dict(zip(names, refs[: len(names)], strict=True))
        res = body({n: r[0] for n, r in by_name.items()}, by_name)
        for k, n in enumerate(outs):
            refs[len(names) + k][0] = res[n].astype(f32)

    def call(*a):
        return pl.pallas_call(
            kernel,
            grid=(batch,),
            in_specs=[spec(shapes[n]) for n in names],
            out_specs=[spec(shapes[n]) for n in outs],
            out_shape=[jax.ShapeDtypeStruct((batch,) + shapes[n], f32) for n in outs],
            compiler_params=plt.CompilerParams(num_warps=warps),
        )(*a)

    shard = aot_h100.h100_sharding()
    sds = [jax.ShapeDtypeStruct((batch,) + shapes[n], f32, sharding=shard) for n in names]
    aot_h100.compile_for_h100(jax.jit(call), *sds)


def measure(piece: str, dot: str, warps: int, batch: int) -> dict:
    cmd = [sys.executable, __file__, "--one", piece, "--dot", dot, "--warps", str(warps)]
    row = {"piece": piece, "what": PIECES[piece], "dot": dot, "num_warps": warps}
    return aot_h100.run_ptxas_report(cmd + ["--batch", str(batch)], row)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pieces", nargs="+", default=list(PIECES), choices=list(PIECES))
    ap.add_argument("--dot", default="highest", help="a key of fused.DOT_PRECISIONS")
    ap.add_argument("--warps", type=int, default=8, help="Triton warps per program")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--out", default=None, help="JSON file for the table")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    from jaxdmpc import fused

    if a.dot not in fused.DOT_PRECISIONS:
        ap.error(f"--dot: {a.dot!r} is not one of {sorted(fused.DOT_PRECISIONS)}")
    if a.warps not in fused.WARP_COUNTS:
        ap.error(f"--warps: {a.warps} is not one of {list(fused.WARP_COUNTS)}")
    if a.one:
        _compile_one(a.one, a.dot, a.warps, a.batch)
        return []
    print(f"dot {a.dot}, {a.warps} warps")
    print(f"{'piece':20s} {'regs':>5s} {'stack B':>8s} {'spill st B':>10s} {'spill ld B':>10s}")
    rows = []
    for piece in a.pieces:
        r = measure(piece, a.dot, a.warps, a.batch)
        rows.append(r)
        if "error" in r:
            print(f"{piece:20s} FAILED rc {r['rc']}: {r['error'][-400:]}")
            continue
        print(f"{piece:20s} {r['registers']:5d} {r['stack_frame_bytes']:8d} "
              f"{r['spill_store_bytes']:10d} {r['spill_load_bytes']:10d}", flush=True)  # fmt: skip
    if a.out:
        import jax

        with open(a.out, "w") as f:
            json.dump({"target": f"{aot_h100.H100_NAME} (compile-only)", "jax": jax.__version__,
                       "batch": a.batch, "dot": a.dot, "num_warps": a.warps,
                       "date": time.strftime("%Y-%m-%d"), "rows": rows},
                      f, indent=1)  # fmt: skip
    return rows


if __name__ == "__main__":
    main()
