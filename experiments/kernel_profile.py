"""Where a batched program's device time goes, kernel by kernel: a profiler trace read back.

Reproduces no paper figure; it is issue 5's answer to "what limits it" where XLA's counts
leave half the time unexplained (the DMPC solve on an H100: 44 % of the bandwidth, 1.6 % of
the float32 rate, 2026-12-21). One compiled program is run once untraced (the warm-up) and
once under ``jax.profiler.trace``; the trace's Chrome-JSON form (written by JAX itself, no
other package) gives every kernel's start and duration on the device (on the CPU, where no
device plane exists, the XLA thunks of the host's threads stand in: the test's form). From it:

* ``span``: first kernel start to last kernel end; ``busy``: the union of the kernels'
  intervals; ``idle = span - busy`` is the time the card waits between kernels (launches,
  host round trips of while loops' conditions);
* per HLO instruction (the ``hlo_op`` of each kernel): launches, total and mean time, and its
  buffer bytes from the compiled module's text (result plus operands: an upper bound of what
  the kernel must move, since a fused slice of a large operand counts the whole operand),
  hence an achieved rate against the bandwidth measured in the same run
  (:func:`jaxdmpc.benchmarks.roofline.ceilings`);
* the shares of the busy time spent in kernels at under 10 %, 10-50 % and over 50 % of that
  bandwidth, and in kernels under 10 us (launch-latency-bound at any batch).

Control-flow thunks (``while``, ``conditional``, ``call``: on the CPU they contain their
bodies' thunks) are counted through their children only.

Programs (``--what``): ``solver``, the vmapped DMPC solve of ``jaxdmpc bench solver``
(paper's horizons, random pushed states, one call: passes none); ``physics``, the plain MJX
reference of ``jaxdmpc bench rollout`` (``--steps`` held steps of the iCub). Prints a table,
writes JSON (``--out``; the trace itself is left in ``--logdir``).

    python experiments/kernel_profile.py --what solver --batch 131072 --out k.json
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import gzip
import json
import os
import re
import tempfile
from collections import defaultdict

import jax
import jax.numpy as jnp
import numpy as np

BANDS = (0.1, 0.5)  # achieved / measured bandwidth: the bands of the summary
SHORT_US = 10.0  # a kernel under this many microseconds is bound by launch latency
# host thunks of control flow contain their bodies' thunks (the CPU's trace nests them):
# counted through their children only
CONTAINERS = ("while", "conditional", "call")
_DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2,
                "s32": 4, "u32": 4, "f32": 4, "s64": 8, "u64": 8, "f64": 8, "c64": 8,
                "c128": 16}  # fmt: skip
_SHAPE = re.compile(r"\b(" + "|".join(_DTYPE_BYTES) + r")\[([\d,]*)\]")
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+)\s*=\s*(.+?)\s+([a-z][\w\-]*)\((.*)$")
_OPERAND = re.compile(r"%([\w.\-]+)")


def shape_bytes(text: str) -> int:
    """Bytes of every array type written in ``text`` (a tuple type: the sum of its parts)."""
    total = 0
    for dtype, dims in _SHAPE.findall(text):
        n = int(np.prod([int(d) for d in dims.split(",") if d])) if dims else 1
        total += n * _DTYPE_BYTES[dtype]
    return total


def _operand_text(rest: str) -> str:
    """The text inside the opening parenthesis of ``opcode(`` up to its match."""
    depth = 1
    for i, ch in enumerate(rest):
        depth += ch == "("
        depth -= ch == ")"
        if depth == 0:
            return rest[:i]
    return rest


def hlo_buffer_bytes(hlo_text: str) -> dict[str, dict]:
    """Per instruction of an HLO module's text: ``{"opcode", "bytes"}``, bytes = its result's
    plus its operands' (operands looked up by name: instruction names are unique in a
    module). Instructions of fused computations are listed too; a kernel's ``hlo_op`` names
    the fusion (or custom call) that it runs."""
    result, ops = {}, {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if m:
            name, rtype, opcode, rest = m.groups()
            result[name] = shape_bytes(rtype)
            ops[name] = (opcode, _OPERAND.findall(_operand_text(rest)))
    return {
        name: {"opcode": op, "bytes": result[name] + sum(result.get(a, 0) for a in args)}
        for name, (op, args) in ops.items()
    }


def read_trace(logdir: str) -> list[dict]:
    """The newest ``*.trace.json.gz`` under ``logdir`` (Chrome trace events)."""
    paths = [p for p in glob.glob(os.path.join(logdir, "**", "*.trace.json.gz"), recursive=True)
             if not os.path.basename(p).startswith("perfetto")]  # fmt: skip
    if not paths:
        raise FileNotFoundError(f"no *.trace.json.gz under {logdir}")
    with gzip.open(max(paths, key=os.path.getmtime)) as f:
        return json.load(f)["traceEvents"]


def kernel_events(events: list[dict]) -> tuple[list[dict], str]:
    """Complete events (``ph == "X"``) of the device's kernels: on a GPU the "Stream" lines of
    each ``/device:`` process (not its derived lines "XLA Ops", "XLA Modules", ...); where no
    device process has any (the CPU), the host's events that carry an ``hlo_op``. Returns
    (events, source)."""
    meta = [e for e in events if e.get("ph") == "M"]
    names = {(e["pid"], e.get("tid")): e["args"]["name"] for e in meta
             if e.get("name") in ("process_name", "thread_name")}  # fmt: skip
    device_pids = {e["pid"] for e in meta if e.get("name") == "process_name"
                   and e["args"]["name"].startswith("/device:")}  # fmt: skip
    xs = [e for e in events if e.get("ph") == "X" and "dur" in e]
    dev = [e for e in xs if e["pid"] in device_pids
           and names.get((e["pid"], e.get("tid")), "").lower().startswith("stream")]  # fmt: skip
    if dev:
        return dev, "device streams"
    return [e for e in xs if "hlo_op" in e.get("args", {})], "host thunks (no device plane)"


def union_length(intervals) -> float:
    """Total length covered by ``(start, end)`` intervals."""
    total, cur_s, cur_e = 0.0, None, None
    for s, e in sorted(intervals):
        if cur_e is None or s > cur_e:
            if cur_e is not None:
                total += cur_e - cur_s
            cur_s, cur_e = s, e
        else:
            cur_e = max(cur_e, e)
    return total + (cur_e - cur_s if cur_e is not None else 0.0)


def _hlo_name(e: dict, table: dict) -> str:
    """The HLO instruction a kernel event runs: its ``hlo_op`` argument, else its name as
    such, or with a last ``_N`` read as ``.N`` (XLA's kernel names replace the dot)."""
    op = e.get("args", {}).get("hlo_op")
    if op:
        return op
    name = e["name"]
    if name not in table:
        alt = re.sub(r"_(\d+)$", r".\1", name)
        if alt in table:
            return alt
    return name


def summarise(kernels: list[dict], table: dict, bandwidth: float, top: int = 25) -> dict:
    """Span, busy and idle time, and the per-instruction rows (see the module note);
    ``bandwidth`` in bytes/s."""
    named = [(_hlo_name(e, table), e) for e in kernels]
    named = [(op, e) for op, e in named if table.get(op, {}).get("opcode") not in CONTAINERS]
    kernels = [e for _, e in named]
    if not kernels:
        raise ValueError("kernels: empty (the trace holds no kernel event)")
    iv = [(e["ts"], e["ts"] + e["dur"]) for e in kernels]  # microseconds
    span = max(b for _, b in iv) - min(a for a, _ in iv)
    busy = union_length(iv)
    per = defaultdict(lambda: {"launches": 0, "us": 0.0, "kernel_names": set()})
    for op, e in named:
        r = per[op]
        r["launches"] += 1
        r["us"] += e["dur"]
        r["kernel_names"].add(e["name"])
    rows, bands = [], {"under_10pct": 0.0, "10_to_50pct": 0.0, "over_50pct": 0.0,
                       "unknown_bytes": 0.0}  # fmt: skip
    short = 0.0
    kernel_us = sum(r["us"] for r in per.values())
    for op, r in sorted(per.items(), key=lambda kv: -kv[1]["us"]):
        info = table.get(op)
        mean = r["us"] / r["launches"]
        rate = info["bytes"] * r["launches"] / (r["us"] * 1e-6) if info and r["us"] > 0 else None
        frac = rate / bandwidth if rate is not None else None
        if frac is None:
            bands["unknown_bytes"] += r["us"]
        elif frac < BANDS[0]:
            bands["under_10pct"] += r["us"]
        elif frac < BANDS[1]:
            bands["10_to_50pct"] += r["us"]
        else:
            bands["over_50pct"] += r["us"]
        if mean < SHORT_US:
            short += r["us"]
        rows.append({"hlo_op": op, "opcode": info["opcode"] if info else None,
                     "kernel_names": sorted(r["kernel_names"])[:3], "launches": r["launches"],
                     "total_us": r["us"], "mean_us": mean, "share_of_kernel_time":
                     r["us"] / kernel_us, "buffer_bytes": info["bytes"] if info else None,
                     "achieved_bytes_per_s": rate, "fraction_of_bandwidth": frac})  # fmt: skip
    return {
        "kernels": len(kernels),
        "distinct_hlo_ops": len(per),
        "span_us": span,
        "busy_us": busy,
        "idle_us": span - busy,
        "idle_fraction": (span - busy) / span if span > 0 else 0.0,
        "kernel_time_us": kernel_us,
        "kernel_time_share_by_bandwidth_band": {k: v / kernel_us for k, v in bands.items()},
        "kernel_time_share_under_10us_mean": short / kernel_us,
        "mean_kernel_us": kernel_us / len(kernels),
        "rows": rows[:top],
    }


def profile(fn, args, logdir: str) -> tuple[list[dict], str, dict]:
    """Compile ``fn`` for ``args``, run it once untraced and once traced into ``logdir``.
    Returns (kernel events, their source, the buffer-bytes table of its HLO)."""
    compiled = jax.jit(fn).lower(*args).compile()
    jax.block_until_ready(compiled(*args))
    with jax.profiler.trace(logdir, create_perfetto_trace=True):
        jax.block_until_ready(compiled(*args))
    kernels, source = kernel_events(read_trace(logdir))
    return kernels, source, hlo_buffer_bytes(compiled.as_text())


def _program(what: str, batch: int, steps: int, line_search="sequential", max_iter=None):
    """(fn, args, unit count) of ``--what``; the solver's ``dmpc.line_search`` and
    ``dmpc.max_iter`` (9: the first pass of ``jaxdmpc.many.solve_many``'s default passes,
    which the whole batch runs)."""
    from jaxdmpc.batching import chunked_vmap, default_chunk
    from jaxdmpc.benchmarks.solver import _solve_u_it
    from jaxdmpc.benchmarks.states import random_pushed_problems
    from jaxdmpc.problem import DMPCConfig

    if what == "solver":
        c = DMPCConfig(line_search=line_search)
        if max_iter is not None:
            c = dataclasses.replace(c, max_iter=max_iter)
        batch_p = random_pushed_problems(c, batch, seed=batch)
        return chunked_vmap(lambda p: _solve_u_it(c, p), default_chunk()), (batch_p,), batch
    from jaxdmpc.benchmarks.rollout import held_physics
    from jaxdmpc.sim import closed_loop as cl

    robot = cl.make_robot(cl.SimConfig(), 0.53)
    d0 = cl.initial_data(robot)
    hold = jnp.zeros((robot.model.nu,), jnp.float32)
    qpos = jnp.broadcast_to(d0.qpos, (batch,) + d0.qpos.shape)
    return cl.rollout_batch(held_physics(robot, d0, hold, steps)), (qpos,), batch * steps


def print_table(s: dict, unit: str, units: int) -> None:
    print(
        f"kernels {s['kernels']} ({s['kernels'] / units:.3g} per {unit} of the batch's), "
        f"span {s['span_us'] / 1e3:.2f} ms, busy {s['busy_us'] / 1e3:.2f} ms, "
        f"idle {100 * s['idle_fraction']:.1f} %, mean kernel {s['mean_kernel_us']:.1f} us"
    )
    b = s["kernel_time_share_by_bandwidth_band"]
    print("kernel time by achieved bandwidth: " + ", ".join(f"{k} {100 * v:.1f} %"
                                                            for k, v in b.items())
          + f"; in kernels under {SHORT_US:.0f} us: "
          f"{100 * s['kernel_time_share_under_10us_mean']:.1f} %")  # fmt: skip
    print("| hlo op | opcode | launches | total ms | mean us | share | MB | % bandwidth |")
    print("|---|---|---|---|---|---|---|---|")
    for r in s["rows"]:
        mb = f"{r['buffer_bytes'] / 1e6:.2f}" if r["buffer_bytes"] is not None else "?"
        fr = r["fraction_of_bandwidth"]
        print(
            f"| {r['hlo_op']} | {r['opcode']} | {r['launches']} | {r['total_us'] / 1e3:.3f} | "
            f"{r['mean_us']:.1f} | {100 * r['share_of_kernel_time']:.1f} % | {mb} | "
            f"{'?' if fr is None else f'{100 * fr:.1f}'} |"
        )


def main(argv=None) -> dict:
    from jaxdmpc.benchmarks import roofline

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--what", choices=("solver", "physics"), default="solver")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=50, help="physics: held steps per rollout")
    ap.add_argument(
        "--line-search",
        default="sequential",
        choices=("sequential", "parallel", "ray"),
        help="solver: dmpc.line_search",
    )
    ap.add_argument(
        "--max-iter",
        type=int,
        default=None,
        help="solver: dmpc.max_iter (default the config's 50; 9 is the first pass)",
    )
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--logdir", default=None, help="where the trace goes (default: a temp dir)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.batch < 1:
        ap.error(f"--batch: {a.batch}; allowed: an integer >= 1")
    ceil = roofline.ceilings()
    if a.max_iter is not None and a.max_iter < 1:
        ap.error(f"--max-iter: {a.max_iter}; allowed: an integer >= 1")
    fn, args, units = _program(a.what, a.batch, a.steps, a.line_search, a.max_iter)
    logdir = a.logdir or tempfile.mkdtemp(prefix="kernel_profile_")
    kernels, source, table = profile(fn, args, logdir)
    s = summarise(kernels, table, ceil["bandwidth_bytes_per_s"], a.top)
    unit = "solve" if a.what == "solver" else "environment-step"
    print(
        f"# {ceil['device']}, {a.what}, batch {a.batch}, kernels from {source}, bandwidth "
        f"{ceil['bandwidth_bytes_per_s'] / 1e9:.0f} GB/s (same run)"
    )
    print_table(s, unit, units)
    result = {"what": a.what, "batch": a.batch, "steps": a.steps if a.what == "physics" else None,
              "line_search": a.line_search if a.what == "solver" else None,
              "max_iter": a.max_iter if a.what == "solver" else None,
              "device": ceil["device"], "source": source, "ceilings": ceil, "jax": jax.__version__,
              "xla_flags": os.environ.get("XLA_FLAGS", ""), "logdir": logdir,
              "band_edges": BANDS, "short_kernel_us": SHORT_US, **s}  # fmt: skip
    if a.out:
        with open(a.out, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main()
