"""How far from the card's limits: measured ceilings and XLA's cost counts.

* :func:`ceilings` measures, once per run on the device the benchmark uses, the two roofs of
  the method in the device tool's METHOD.md: memory bandwidth (a device-to-device pass over
  a large float32 array, bytes read plus bytes written) and float32 arithmetic rate (a large
  matrix product at ``precision=HIGHEST``, true float32, no tf32 shortcut: our hot loops are
  float32 element-wise and small-matrix work, so a tf32 roof would flatter nobody).
* :func:`xla_cost` reads XLA's cost analysis of a compiled program (FLOPs, bytes accessed).
  XLA counts the body of every ``while``/``scan`` loop **once**, whatever its trip count, so
  a count of a looped program is a lower bound on one trip through its loops; the benchmarks
  say per what unit each count is taken (one physics step, one DMPC iteration).
* :func:`fractions`: achieved rates (count x units per second) over the ceilings. XLA's
  "bytes accessed" counts every operand of every fused kernel as a memory access, cache hits
  included: a small working set that stays in cache (one DMPC solve on a CPU core) can show
  more than 100% of the measured DRAM bandwidth. Over a batch that does not fit in cache (a
  GPU batch of thousands) the count is close to the real traffic.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np


def best_time(f, args, repeats: int) -> float:
    """Best of ``repeats`` timed calls of ``f(*args)`` after one untimed warm-up call."""
    jax.block_until_ready(f(*args))
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return float(best)


def compile_and_time(fn, args, repeats: int):
    """jit-compile ``fn`` for ``args``, then time it (best of ``repeats`` after a warm-up).
    Returns (seconds, compile seconds, :func:`xla_cost` of the compiled program)."""
    compiled, t_compile = compile_only(fn, args)
    return best_time(compiled, args, repeats), t_compile, xla_cost(compiled)


def compile_only(fn, args):
    """``(compiled, seconds)``: ``jax.jit(fn)`` lowered and compiled for ``args``."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def ceilings(repeats: int = 10) -> dict:
    """Measured memory bandwidth (B/s) and float32 matrix-product rate (FLOP/s) of the
    default device. Sizes fill an accelerator (1 GiB pass, n = 8192 product) and stay small
    on the CPU (64 MiB, n = 1024)."""
    gpu = jax.default_backend() != "cpu"
    n_copy = (1 << 28) if gpu else (1 << 24)  # float32 elements: 1 GiB / 64 MiB
    n_mm = 8192 if gpu else 1024
    key = jax.random.PRNGKey(0)
    x = jax.random.uniform(key, (n_copy,), jnp.float32)
    scale = jax.jit(lambda v: v * jnp.float32(1.000001))  # one read, one write per element
    t_copy = best_time(scale, (x,), repeats)
    a = jax.random.normal(key, (n_mm, n_mm), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (n_mm, n_mm), jnp.float32)
    mm = jax.jit(lambda p, q: jnp.matmul(p, q, precision=jax.lax.Precision.HIGHEST))
    t_mm = best_time(mm, (a, b), max(3, repeats // 2))
    dev = jax.devices()[0]
    return {
        "device": getattr(dev, "device_kind", str(dev)),
        "bandwidth_bytes_per_s": 2 * 4 * n_copy / t_copy,
        "f32_flops_per_s": 2 * n_mm**3 / t_mm,
        "copy_bytes": 2 * 4 * n_copy,
        "matmul_n": n_mm,
    }


def xla_cost(compiled) -> dict:
    """FLOPs and bytes accessed of a compiled program (NaN where the backend gives none)."""
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, list | tuple) else ca
        return {"flops": float(ca.get("flops", np.nan)),
                "bytes": float(ca.get("bytes accessed", np.nan))}  # fmt: skip
    except Exception:  # cost analysis is optional per backend
        return {"flops": float("nan"), "bytes": float("nan")}


def fractions(flops_per_unit: float, bytes_per_unit: float, units_per_s: float, ceil: dict):
    """Achieved FLOP/s and B/s and their fractions of the measured ceilings."""
    fl = flops_per_unit * units_per_s
    by = bytes_per_unit * units_per_s
    return {
        "achieved_flops_per_s": fl,
        "achieved_bytes_per_s": by,
        "fraction_of_f32_rate": fl / ceil["f32_flops_per_s"],
        "fraction_of_bandwidth": by / ceil["bandwidth_bytes_per_s"],
    }


def tree_bytes(tree) -> int:
    """Bytes of every array leaf of a pytree (per instance: pass an unbatched tree)."""
    return int(sum(np.asarray(x).nbytes for x in jax.tree.leaves(tree) if hasattr(x, "shape")))
