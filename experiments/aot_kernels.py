"""The kernels XLA compiles for an H100, counted without a GPU: the DMPC iteration, its metric
refresh and the whole solve (and plain MJX's step, and the whole-body QP's solvers), vmapped
over a batch.

Reproduces no paper figure; issue 5's static half of ``kernel_profile.py`` (which times the
kernels on a GPU). XLA compiles for a card it does not have (``aot_h100.compile_for_h100``:
jax's compile-only CUDA devices, the real ptxas), so the program the H100 runs can be read
here: for each computation that launches kernels (the entry and every while loop's body and
condition; not fused computations, not reducers), the instructions that launch one (fusions,
custom calls, copies, ...; not parameters, tuples, bitcasts, control flow) and their buffer
bytes per instance (``kernel_profile.hlo_buffer_bytes``: result plus operands, an upper bound
of the traffic). A loop body's kernels run once per trip; the line searches' bodies are
loops inside the iteration.

Needs the GPU machine's jax with its CUDA plugin in a venv of its own (``aot_h100.py``'s
note); for ``--what physics`` also the mujoco and mujoco-mjx wheels of ``.whl``::

    PYTHONPATH=$PWD:$PWD/experiments /tmp/v11/bin/python experiments/aot_kernels.py \\
        --what solver --batch 65536 --out experiments/results/aot_kernels_h100_solver.json
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from collections import Counter

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import aot_h100  # noqa: E402
import kernel_profile  # noqa: E402

# opcodes that launch no kernel of their own on a GPU
NO_KERNEL = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while",
             "conditional", "call", "after-all", "partition-id", "replica-id", "opt-barrier",
             "add-dependency", "copy-start", "copy-done"}  # fmt: skip
_HEADER = re.compile(r"^(ENTRY\s+)?%([\w.\-]+)\s.*\{\s*$")
_NOT_LAUNCHING = re.compile(r"(?:calls|to_apply)=%([\w.\-]+)")


def computations(hlo_text: str) -> dict[str, list[str]]:
    """Computation name -> its instruction lines (the entry's name prefixed ``ENTRY ``)."""
    comps, cur = {}, None
    for line in hlo_text.splitlines():
        m = _HEADER.match(line)
        if m:
            cur = ("ENTRY " if m[1] else "") + m[2]
            comps[cur] = []
        elif cur is not None and line.strip() == "}":
            cur = None
        elif cur is not None and line.strip():
            comps[cur].append(line)
    return comps


def launching_kernels(hlo_text: str, batch: int, every: bool = False) -> dict[str, dict]:
    """Per computation that launches kernels: the kernel-launching instructions, their
    opcodes and buffer bytes per instance (see the module note); the five largest, or with
    ``every`` all of them in program order (``"kernels_in_order"``, with each one's result
    type and operands: what a kernel reads and writes, for a by-hand reading of where a loop
    body's bytes go)."""
    comps = computations(hlo_text)
    table = kernel_profile.hlo_buffer_bytes(hlo_text)
    inner = set()  # fused computations and reducers: run inside another kernel
    for lines in comps.values():
        for line in lines:
            inner.update(_NOT_LAUNCHING.findall(line) if " fusion(" in line or "to_apply" in line
                         else [])  # fmt: skip
    out = {}
    for name, lines in comps.items():
        if name.removeprefix("ENTRY ") in inner:
            continue
        ops = []
        for line in lines:
            m = kernel_profile._INSTR.match(line)
            if m and m[3] not in NO_KERNEL:
                ops.append((m[1], m[3], table[m[1]]["bytes"] / batch, m[2], m[4]))
        if ops:
            by_op = Counter(op for _, op, *_ in ops)
            rows = [{"hlo_op": n, "opcode": o, "bytes_per_instance": b} for n, o, b, *_ in ops]
            largest = sorted(rows, key=lambda r: -r["bytes_per_instance"])[:5]
            out[name] = {"kernels": len(ops), "bytes_per_instance": sum(r[2] for r in ops),
                         "by_opcode": dict(by_op.most_common()), "largest": largest}  # fmt: skip
            if every:
                reads = kernel_profile._OPERAND.findall
                out[name]["kernels_in_order"] = [
                    {**r, "result": rt, "operands": reads(kernel_profile._operand_text(rest))}
                    for r, (*_, rt, rest) in zip(rows, ops, strict=True)
                ]
    return out


def _programs(what: str, batch: int, line_search: str = "sequential"):
    """name -> (jitted fn, ShapeDtypeStruct args) of ``--what`` (the DMPC's line search
    ``line_search``)."""
    import jax
    import jax.numpy as jnp

    shard = aot_h100.h100_sharding()

    def sds(tree):
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct((batch,) + jnp.shape(x), x.dtype,
                                                           sharding=shard), tree)  # fmt: skip

    cpu = jax.devices("cpu")[0]
    if what == "solver":
        from jaxdmpc import dual_decomposition as dd
        from jaxdmpc import preconditioning as pc
        from jaxdmpc.benchmarks.solver import _solve_u_it
        from jaxdmpc.benchmarks.states import random_pushed_problems
        from jaxdmpc.problem import DMPCConfig

        c = DMPCConfig(line_search=line_search)
        with jax.default_device(cpu):
            p = jax.tree.map(lambda x: x[0], random_pushed_problems(c, 1, seed=1))
            s0 = dd.init_state(c, p)
            hz = pc.height_tracking_hessian(c, p)
            mt = dd._metrics_at(c, p, s0, hz)
        return {
            "one iteration (dd._iterate)": (
                jax.jit(jax.vmap(lambda p, m, s: dd._iterate(c, p, m, s)[0])), (p, mt, s0)),
            "one metric refresh (dd._metrics_at)": (
                jax.jit(jax.vmap(lambda p, s, h: dd._metrics_at(c, p, s, h))), (p, s0, hz)),
            "the whole solve (bench solver's, passes none)": (jax.jit(jax.vmap(
                lambda p: _solve_u_it(c, p))), (p,)),
        }, sds  # fmt: skip
    if what == "wbc":
        # the whole-body QP's two null-space solvers at its shapes (74 variables, 18
        # equalities, 92 inequality rows; the ADMM's 72 rows), each wbc.factor the GPU can
        # take: cuSOLVER's Cholesky against the explicit inverse (the Pallas kernel)
        from jaxdmpc import admmqp, ipqp

        n, m, p, r = 74, 18, 92, 72  # only the shapes are compiled for: zeros
        q = [jnp.zeros(s, jnp.float32) for s in ((n, n), (n,), (m, n), (m,), (p, n), (p,))]
        box = (*q[:4], jnp.zeros((r, n), jnp.float32), jnp.zeros((r,)), jnp.zeros((r,)))
        progs = {}
        for f in ("cholesky", "inverse"):
            progs[f"interior point, 12 iterations, factor {f}"] = (
                jax.jit(jax.vmap(lambda *a, f=f: ipqp.solve_qp(*a, iters=12, factor=f).x)),
                tuple(q),
            )
            progs[f"ADMM, 40 iterations, factor {f}"] = (
                jax.jit(jax.vmap(lambda *a, f=f: admmqp.solve_eq_box(*a, iters=40, factor=f).x)),
                box,
            )
        return progs, sds
    from jaxdmpc.benchmarks.rollout import held_step
    from jaxdmpc.sim import closed_loop as cl

    with jax.default_device(cpu):
        robot = cl.make_robot(cl.SimConfig(), 0.53)
        d0 = cl.initial_data(robot)
    step = held_step(robot, jnp.zeros((robot.model.nu,), jnp.float32))
    return {"one plain MJX step (bench rollout's)": (
        jax.jit(jax.vmap(lambda q: step(d0.replace(qpos=q)).qpos)), (d0.qpos,))}, sds  # fmt: skip


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--what", choices=("solver", "physics", "wbc"), default="solver")
    ap.add_argument("--batch", type=int, default=65536)
    ap.add_argument(
        "--line-search",
        default="sequential",
        choices=("sequential", "parallel", "ray"),
        help="solver: dmpc.line_search",
    )
    ap.add_argument(
        "--every-kernel",
        action="store_true",
        help="record every kernel of each computation in order, not only the five largest",
    )
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    for k, v in aot_h100._ENV.items():
        if k.startswith(("CUDA", "JAX")):
            os.environ.setdefault(k, v)
    import jax

    progs, sds = _programs(a.what, a.batch, a.line_search)
    result = {"target": f"{aot_h100.H100_NAME} (compile-only)", "jax": jax.__version__,
              "batch": a.batch, "line_search": a.line_search,
              "date": time.strftime("%Y-%m-%d"), "programs": {}}  # fmt: skip
    for name, (fn, args) in progs.items():
        t0 = time.perf_counter()
        text = aot_h100.compile_for_h100(fn, *sds(args)).as_text()
        comps = launching_kernels(text, a.batch, a.every_kernel)
        total = sum(r["kernels"] for r in comps.values())
        result["programs"][name] = {"compile_s": time.perf_counter() - t0,
                                    "kernels_listed": total, "computations": comps}  # fmt: skip
        print(f"## {name}: {total} kernel-launching instructions in {len(comps)} computations "
              f"(compile {time.perf_counter() - t0:.0f} s)")  # fmt: skip
        for cname, r in sorted(comps.items(), key=lambda kv: -kv[1]["kernels"]):
            print(f"  {cname}: {r['kernels']} kernels, {r['bytes_per_instance'] / 1e3:.1f} KB "
                  f"per instance; {r['by_opcode']}")  # fmt: skip
        if a.out:
            with open(a.out, "w") as f:
                json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main()
