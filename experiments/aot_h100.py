"""Compile the fused DMPC kernel for an H100 on a machine without a GPU, and read what ptxas
says of it: registers per thread, stack frame, spill bytes (BENCHMARKS.md, "The fused
kernel", its third session of 2026-12-18).

Why. The GPU machine is lent for minutes a session, and a Triton kernel's speed depends first
on whether its working set fits in registers. XLA compiles for a GPU it does not have when
given the card's description (a ``TargetConfig``: jax's compile-only devices,
``jax.experimental.topologies``), and runs the real ptxas of the ``nvidia-cuda-nvcc`` wheel,
which reports each kernel's registers and spills. So register pressure can be worked on here,
and only the speed waits for a GPU.

Needs the GPU machine's jax with its CUDA plugin, in a venv of its own (the CUDA wheels are
several GB; nothing here needs a driver) and a Python of 3.12 or later (jax 0.11's floor;
this VM's ``python3`` is 3.11, its 3.12 is ``/root/.pyenv/versions/3.12.1/bin/python3.12``)::

    python3.12 -m venv /tmp/v11 && /tmp/v11/bin/pip install "jax[cuda12]==0.11.2" numpy scipy
    PYTHONPATH=$PWD /tmp/v11/bin/python experiments/aot_h100.py \\
        --variants highest:8 highest:4 highest:16 tf32x3:8 --out experiments/results/aot_h100.json

Each variant (``DOT:WARPS``) compiles in a subprocess of its own (ptxas' report goes to the
process' stderr through XLA's logging), at batch ``--batch``; "stack per program" is the stack
frame times the threads of a program (32 per warp): local memory one instance occupies.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time

# The H100 SXM5 (80 GB HBM3) as XLA describes a CUDA device (TargetConfig.gpu_device_info):
# 132 SMs, 228 KB shared memory and 64 K registers per SM, 50 MB L2, compute capability 9.0
H100_NAME = "NVIDIA H100 80GB HBM3"
H100_TARGET = (
    """
gpu_device_info {
  threads_per_block_limit: 1024
  threads_per_warp: 32
  shared_memory_per_block: 49152
  shared_memory_per_block_optin: 232448
  shared_memory_per_core: 233472
  threads_per_core_limit: 2048
  core_count: 132
  fpus_per_core: 128
  block_dim_limit_x: 2147483647
  block_dim_limit_y: 65535
  block_dim_limit_z: 65535
  memory_bandwidth: 3352320000000
  l2_cache_size: 52428800
  clock_rate_ghz: 1.98
  device_memory_size: 84929347584
  registers_per_core_limit: 65536
  registers_per_block_limit: 65536
  cuda_compute_capability { major: 9 minor: 0 }
}
platform_name: "CUDA"
dnn_version_info { major: 9 minor: 10 }
runtime_version { major: 12 minor: 9 }
"""
    + f'device_description_str: "{H100_NAME}"\n'
)

_ENV = {
    "CUDA_VISIBLE_DEVICES": "-1",  # no device: compile-only
    "JAX_SKIP_CUDA_CONSTRAINTS_CHECK": "1",  # the plugin's version check calls cuInit
    "TF_CPP_MIN_LOG_LEVEL": "0",
    "TF_CPP_VMODULE": "subprocess_compilation=2",  # ptxas -v's report, per kernel
}
_PTXAS = re.compile(
    r"Compiling entry function '(?P<name>[^']+)'.*?"
    r"(?P<stack>\d+) bytes stack frame, (?P<st>\d+) bytes spill stores, "
    r"(?P<ld>\d+) bytes spill loads.*?Used (?P<regs>\d+) registers",
    re.S,
)


def parse_ptxas(log: str, entry: str = "kernel") -> dict | None:
    """ptxas' report on the entry function ``entry`` (Pallas names its kernel so)."""
    for m in _PTXAS.finditer(log):
        if m["name"] == entry:
            return {
                "registers": int(m["regs"]),
                "stack_frame_bytes": int(m["stack"]),
                "spill_store_bytes": int(m["st"]),
                "spill_load_bytes": int(m["ld"]),
            }
    return None


def h100_sharding():
    """The sharding of an array on one compile-only H100 (no device needed)."""
    from jax.experimental import topologies
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    topo = topologies.get_topology_desc(
        platform="cuda", target_config=H100_TARGET, topology="1x1x1"
    )
    return NamedSharding(topologies.make_mesh(topo, (1,), ("d",)), P())


def compile_for_h100(fn, *args):
    """Lower the jitted ``fn`` at ``args`` (ShapeDtypeStructs on :func:`h100_sharding`) for
    CUDA and compile it (ptxas reports on stderr), printing "COMPILED <seconds>". Returns the
    compiled program (its ``as_text()`` is the HLO the H100 would run)."""
    from jax.sharding import AbstractDevice, AbstractMesh, use_abstract_mesh

    # Pallas reads the compute capability from an (abstract) device while lowering
    h100 = AbstractMesh((), (), abstract_device=AbstractDevice(H100_NAME, None, "cuda"))
    t0 = time.perf_counter()
    with use_abstract_mesh(h100):
        lowered = fn.trace(*args).lower(lowering_platforms=("cuda",))
    compiled = lowered.compile()
    print(f"COMPILED {time.perf_counter() - t0:.1f}", flush=True)
    return compiled


def run_ptxas_report(cmd: list[str], row: dict) -> dict:
    """Run ``cmd`` (a script's compile subprocess) with the compile-only environment; add its
    return code, compile seconds and ptxas' report on the kernel (or the error) to ``row``."""
    p = subprocess.run(cmd, env=dict(os.environ, **_ENV), capture_output=True, text=True)
    row["rc"] = p.returncode
    m = re.search(r"COMPILED ([\d.]+)", p.stdout)
    row["compile_s"] = float(m[1]) if m else None
    rep = parse_ptxas(p.stderr)
    if p.returncode or rep is None:
        row["error"] = (p.stderr[-2000:] or p.stdout[-2000:]).strip()
    else:
        row.update(rep)
    return row


def _compile_one(dot: str, warps: int, batch: int, n_b: int | None = None) -> None:
    """In the subprocess: compile fused.solve_batch for an H100 (compile-only device)."""
    import jax

    from jaxdmpc import fused
    from jaxdmpc.benchmarks.states import random_pushed_problems
    from jaxdmpc.problem import DMPCConfig

    cfg = DMPCConfig()
    if n_b is not None:  # N = max(n_b, n_s) (DMPCConfig's rule)
        cfg = DMPCConfig(n_b=n_b, n_preview=max(n_b, cfg.n_s))
    with jax.default_device(jax.devices("cpu")[0]):
        one = random_pushed_problems(cfg, 1, seed=1)
    shard = h100_sharding()
    sds = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct((batch,) + x.shape[1:], x.dtype, sharding=shard), one
    )
    fn = jax.jit(
        lambda b: fused.solve_batch(
            cfg, b, method="pallas", interpret=False, dot=dot, num_warps=warps
        )
    )
    compile_for_h100(fn, sds)


def measure(dot: str, warps: int, batch: int, n_b: int | None = None) -> dict:
    cmd = [sys.executable, __file__, "--one", f"{dot}:{warps}", "--batch", str(batch)]
    cmd += [] if n_b is None else ["--n-b", str(n_b)]
    row = {"variant": f"{dot}:{warps}", "dot": dot, "num_warps": warps, "n_b": n_b}
    run_ptxas_report(cmd, row)
    if "error" not in row:
        row["stack_per_program_bytes"] = row["stack_frame_bytes"] * 32 * warps
    return row


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=["highest:8", "tf32x3:8"], metavar="DOT:WARPS")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument(
        "--n-b",
        type=int,
        default=None,
        help="the balance horizon n_b (default: DMPCConfig's, 40: 64-step tiles)",
    )
    ap.add_argument("--out", default=None, help="JSON file for the table")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.one:
        dot, warps = a.one.split(":")
        _compile_one(dot, int(warps), a.batch, a.n_b)
        return []
    variants = []
    for v in a.variants:
        dot, sep, warps = v.partition(":")
        if not (sep and dot and warps.isdigit()):
            ap.error(f"--variants: {v!r} is not DOT:WARPS (for example highest:8, tf32x3:4)")
        variants.append((v, dot, int(warps)))
    rows = []
    print(f"{'variant':14s} {'regs':>5s} {'stack B':>8s} {'spill st B':>10s} {'spill ld B':>10s} "
          f"{'stack/program':>14s} {'compile':>8s}")  # fmt: skip
    for v, dot, warps in variants:
        r = measure(dot, warps, a.batch, a.n_b)
        rows.append(r)
        if "error" in r:
            print(f"{v:14s} FAILED rc {r['rc']}: {r['error'][-400:]}")
            continue
        print(f"{v:14s} {r['registers']:5d} {r['stack_frame_bytes']:8d} "
              f"{r['spill_store_bytes']:10d} {r['spill_load_bytes']:10d} "
              f"{r['stack_per_program_bytes'] / 2**20:11.2f} MiB {r['compile_s']:7.1f}s",
              flush=True)  # fmt: skip
    if a.out:
        import jax

        with open(a.out, "w") as f:
            json.dump({"target": f"{H100_NAME} (compile-only)", "jax": jax.__version__,
                       "batch": a.batch, "n_b": a.n_b, "date": time.strftime("%Y-%m-%d"),
                       "rows": rows},
                      f, indent=1)  # fmt: skip
    return rows


if __name__ == "__main__":
    main()
