"""``jaxdmpc bench solver``: the DMPC against CasADi + IPOPT on problem (11a), and throughput.

Part 1, same problem, same states, one run: for every state of
:data:`jaxdmpc.benchmarks.states.PUSHES` and the two where constraint (2) binds
(:func:`jaxdmpc.benchmarks.states.bound_active_problems`), the median wall time of one jitted
DMPC solve (float32, ``block_until_ready``) and of one IPOPT solve of the sparse
multiple-shooting NLP (:mod:`jaxdmpc.casadi_reference`, built once, timed around the IPOPT call
alone), their ratio, and the relative objective gap (both solutions evaluated with
``cost_11a`` in float64).

Part 2, batched throughput: ``jax.vmap`` of the solve over random pushed states (on the CPU
in chunks of :data:`jaxdmpc.batching.CPU_CHUNK`, the guard against the batched-LAPACK
deadlock), solves per second per batch size, for each preview evaluation.

Prints a table and writes JSON with the machine, versions and date.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import itertools
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import dual_decomposition as dd
from .. import fused
from .. import objectives as obj
from ..batching import chunked_vmap, counted_width, default_chunk
from ..errors import ConfigError
from ..linalg import gpu_inverse_method, matmul_precision
from ..many import pad_to_bucket, pass_bounds, solve_many
from ..problem import MAX_FIRST_BLOCKS, DMPCConfig, block_end, blocks_for
from . import roofline
from .states import PUSHES, bound_active_problems, random_pushed_problems, walking_problem


def _median_time(f, *args, repeats: int) -> float:
    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def ipopt_states(cfg: DMPCConfig, dtype) -> dict:
    """The states of the IPOPT comparison: the walking state and its pushes
    (:data:`states.PUSHES`), and the two at whose optimum constraint (2) binds
    (:func:`states.bound_active_problems`)."""
    probs = {name: walking_problem(cfg, push, dtype) for name, push in PUSHES.items()}
    return probs | bound_active_problems(cfg, dtype)


def _cost64(cfg, p64, U, V) -> float:
    with jax.enable_x64(True):
        return float(
            obj.cost_11a(cfg, p64, jnp.asarray(U, jnp.float64), jnp.asarray(V, jnp.float64))
        )


def machine() -> dict:
    dev = jax.devices()[0]
    return {
        "platform": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "n_devices": jax.device_count(),
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "matmul_precision": matmul_precision(),
        "gpu_inverse": gpu_inverse_method(),  # batched SPD inverses on a GPU
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


# IPOPT's tol for the second, looser reference: the DMPC stops at a consensus residual of
# 1e-3 and relative steps of 5e-4 (objective gaps 1e-8 to 3e-5 measured), so against
# IPOPT's default 1e-8 the comparison favours IPOPT's accuracy; at 1e-4 IPOPT stops about
# as early as the DMPC does (its own gap, against the 1e-8 solve, is in the row).
IPOPT_LOOSE_TOL = 1e-4


def compare_ipopt(cfg: DMPCConfig, repeats: int) -> list[dict]:
    from ..casadi_reference import IpoptReference

    ref = IpoptReference(cfg)
    loose = IpoptReference(cfg, tol=IPOPT_LOOSE_TOL)
    solve = jax.jit(lambda p: dd.solve(cfg, p))
    rows = []
    with jax.enable_x64(True):
        probs64 = ipopt_states(cfg, jnp.float64)
    for name, p in ipopt_states(cfg, jnp.float32).items():
        t_dmpc = _median_time(solve, p, repeats=repeats)
        sol = solve(p)
        with jax.enable_x64(True):
            ip = [ref.solve(probs64[name]) for _ in range(max(3, repeats // 2))]
            lo = [loose.solve(probs64[name]) for _ in range(max(3, repeats // 2))]
        t_ip = float(np.median([r.solve_time_s for r in ip]))
        t_lo = float(np.median([r.solve_time_s for r in lo]))
        c_dmpc = _cost64(cfg, probs64[name], sol.U, sol.V)
        c_ip = float(ip[0].cost_jax)
        rows.append(
            {
                "state": name,
                "dmpc_ms": 1e3 * t_dmpc,
                "ipopt_ms": 1e3 * t_ip,
                "speedup": t_ip / t_dmpc,
                "dmpc_iterations": int(sol.iterations),
                "dmpc_converged": bool(sol.flags.converged),
                "ipopt_iterations": int(ip[0].iterations),
                "ipopt_status": ip[0].status,
                # a time of a failed IPOPT solve is no reference: such rows leave the median
                "ipopt_succeeded": all(r.status == "Solve_Succeeded" for r in ip),
                "dmpc_cost": c_dmpc,
                "ipopt_cost": c_ip,
                "objective_gap_rel": (c_dmpc - c_ip) / abs(c_ip),
                "ipopt_loose_tol": IPOPT_LOOSE_TOL,
                "ipopt_loose_ms": 1e3 * t_lo,
                "speedup_loose": t_lo / t_dmpc,
                "ipopt_loose_iterations": int(lo[0].iterations),
                "ipopt_loose_succeeded": all(r.status == "Solve_Succeeded" for r in lo),
                "ipopt_loose_gap_rel": (float(lo[0].cost_jax) - c_ip) / abs(c_ip),
            }
        )
    return rows


def _many_u(c, batch, passes):
    return solve_many(c, batch, passes=passes).U


def executed_work(cfg: DMPCConfig, iterations, passes, chunk=None) -> tuple[float, float]:
    """Iterations and metric blocks a batch runs per instance, from each instance's count. A
    vmapped loop runs every member of a vmap as long as its slowest (in whole metric blocks,
    at most the pass's length); ``chunk`` (the CPU's chunks of
    :func:`jaxdmpc.batching.chunked_vmap`, padded with the last instance) makes each chunk
    its own vmap. The members of a later pass are those still running, padded as
    :func:`jaxdmpc.many.solve_many` pads; its blocks are ``metric_period`` long (the first
    pass's first blocks are ``metric_first_blocks``, a later pass's those not yet run, as in
    one solve)."""
    it = np.asarray(iterations)
    bounds, start, total, blocks = pass_bounds(cfg, passes), 0, 0.0, 0.0
    for k, end in enumerate(bounds):
        left = it[it > start] if k else it
        if left.size == 0:
            break
        if k:
            left = pad_to_bucket(left)
        width = left.size if chunk is None or left.size <= chunk else chunk
        n = -(-left.size // width)
        left = np.concatenate([left, np.full(n * width - left.size, left[-1])])
        worst = left.reshape(n, width).max(axis=1) - start
        # a pass runs whole blocks: the last one in full, frozen past the pass's end
        c = cfg.metric_schedule_after(start)
        cap = block_end(c, end - start)
        ran = np.minimum(block_end(c, worst), cap)
        total += width * ran.sum()
        blocks += width * blocks_for(c, ran).sum()
        start = end
    return float(total / it.size), float(blocks / it.size)


def executed_iterations(cfg: DMPCConfig, iterations, passes, chunk=None) -> float:
    """The iterations of :func:`executed_work`."""
    return executed_work(cfg, iterations, passes, chunk)[0]


def _solve_u_it(c, p):
    """U, the iterations, the trials of both line searches over them, in total and in the
    worst iteration (a vmapped loop runs as long as its slowest instance: these say how long
    that is; dd.IterationLog counts trials up to the accepted step), and whether it
    converged within ``max_iter``."""
    sol = dd.solve(c, p)
    ran = jnp.arange(c.max_iter) < sol.iterations
    evals = jnp.where(ran, sol.log.ls_b + sol.log.ls_s, 0)
    return sol.U, sol.iterations, jnp.sum(evals), jnp.max(evals), sol.flags.converged


def _fused_u_it(c, batch, dot="highest", num_warps=fused.NUM_WARPS):
    sol = fused.solve_batch(c, batch, dot=dot, num_warps=num_warps)
    return sol.U, sol.iterations, sol.flags.converged


def parse_fused_kernel(spec: str) -> tuple[str, int]:
    """``"fused[:DOT][:WARPS]"`` (e.g. ``fused``, ``fused:tf32x3``, ``fused:highest:4``) ->
    (product precision, Triton warps per program); anything else is a ConfigError."""
    allowed = (
        f"'xla' or 'fused[:DOT][:WARPS]', DOT one of {sorted(fused.DOT_PRECISIONS)}, "
        f"WARPS one of {list(fused.WARP_COUNTS)}"
    )
    head, *rest = spec.split(":")
    dot, warps = "highest", fused.NUM_WARPS
    if rest and rest[0] in fused.DOT_PRECISIONS:
        dot, rest = rest[0], rest[1:]
    if rest and rest[0].isdigit() and int(rest[0]) in fused.WARP_COUNTS:
        warps, rest = int(rest[0]), rest[1:]
    if head != "fused" or rest:
        raise ConfigError("kernels", spec, allowed)
    return dot, warps


def check_kernels(kernels) -> None:
    """Every ``--kernels`` entry is ``xla`` or a fused kernel's name (ConfigError otherwise)."""
    for k in kernels:
        if k != "xla":
            parse_fused_kernel(k)


def fused_kernel_name(dot: str, num_warps: int) -> str:
    """The inverse of :func:`parse_fused_kernel` (defaults left out)."""
    return ":".join(
        ["fused"]
        + ([dot] if dot != "highest" else [])
        + ([str(num_warps)] if num_warps != fused.NUM_WARPS else [])
    )


def _timing_fields(b: int, t: float, it) -> dict:
    """The timing keys every throughput row has: batch ``b`` solved in ``t`` seconds, ``it``
    the instances' iteration counts."""
    return {
        "batch": b,
        "seconds": t,
        "solves_per_s": b / t,
        "us_per_solve": 1e6 * t / b,
        "mean_iterations": float(np.mean(it)),
        "max_iterations": int(np.max(it)),
    }


def fused_throughput(
    cfg: DMPCConfig,
    batch_sizes,
    repeats: int,
    ceil: dict,
    rows,
    on_row=None,
    dot="highest",
    num_warps=fused.NUM_WARPS,
):
    """Rows of :func:`throughput` for :func:`jaxdmpc.fused.solve_batch` (its Pallas kernel on
    a GPU, the same per-instance code vmapped by XLA elsewhere: ``kernel`` says which).

    On the GPU each program stops at its own count, in whole metric blocks: executed
    iterations per solve are the mean of ``metric_period * ceil(k / metric_period)``; off
    it the vmapped chunks run as long as their slowest (:func:`executed_iterations`).
    XLA's count covers the first guess and the end of the solve, with the kernel as a
    custom call (its own traffic, about 2.5 KB of inputs and outputs per solve, is not in
    it); the fractions of the ceilings are those of that count, so read the solves per
    second. ``dot``: the
    kernel's matrix-product precision (:data:`jaxdmpc.fused.DOT_PRECISIONS`); ``num_warps``
    its Triton warps per program.
    """
    on_gpu = jax.default_backend() == "gpu"
    period = cfg.metric_period
    for b in batch_sizes:
        batch = random_pushed_problems(cfg, b, seed=b)
        f = (
            jax.jit(functools.partial(_fused_u_it, cfg, dot=dot, num_warps=num_warps))
            .lower(batch)
            .compile()
        )
        cost = roofline.xla_cost(f)
        _, it, conv = (np.asarray(x) for x in f(batch))
        t = _median_time(f, batch, repeats=max(3, repeats // 4))
        # off the GPU the kernel's code runs as chunked_vmap: a chunk's count, and each chunk
        # as long as its slowest instance; on the GPU each program stops at its own count
        width = b if on_gpu else counted_width(b, default_chunk())
        fl, by = cost["flops"] / width, cost["bytes"] / width
        if on_gpu:
            executed = float(np.mean(-(-it // period) * period))
        else:
            executed = executed_iterations(cfg, it, (), default_chunk())
        rows.append(
            {
                "method": fused_kernel_name(dot, num_warps),
                "num_warps": num_warps,
                "kernel": "pallas (Triton)" if on_gpu else "xla (the kernel's code, vmapped)",
                "line_search": cfg.line_search,
                "metric_period": period,
                "passes": [],
                "executed_iterations_per_solve": executed,
                **_timing_fields(b, t, it),
                "mean_line_search_evals_per_iteration": float("nan"),
                "max_line_search_evals_in_one_iteration": -1,
                "not_converged": int(np.sum(~conv)),
                "xla_flops_per_solve_loop_body_once": fl,
                "xla_bytes_per_solve_loop_body_once": by,
                "est_flops_per_solve": fl,
                "est_bytes_per_solve": by,
                **roofline.fractions(fl, by, b / t, ceil),
            }
        )
        if on_row is not None:
            on_row(rows)
    return rows


def throughput(
    cfg: DMPCConfig,
    batch_sizes,
    methods,
    repeats: int,
    ceil: dict,
    on_row=None,
    line_searches=("ray",),
    pass_sets=((),),
    metric_periods=None,
    kernels=("xla",),
) -> list[dict]:
    """Solves per second per batch size, preview method, line search and passes
    (:func:`jaxdmpc.many.solve_many`; ``()`` is one vmapped solve), with the estimate of the
    work per solve (:data:`EST_BASIS`, :func:`estimate_per_solve`: XLA counts each loop's
    body once, so the solve's count is completed with its metric refreshes and iterations
    counted apart, times the blocks and iterations the batch executed) against the
    ceilings; ``executed_iterations_per_solve`` is what the batch ran (a vmapped loop runs
    every instance as long as the pass's slowest). Until 2026-12-21 the estimate was the
    solve's count times the mean iteration count, which multiplied the set-up and the
    metric refresh by it too (on the CPU the refresh is 1.8 of the solve's 2.7 MFLOP and an
    iteration 0.16): the fractions of BENCHMARKS.md's H100 tables of that date and before
    are over-estimates. ``metric_periods`` (default: the
    config's) are the ``dmpc.metric_period`` values to compare, each an int (blocks of that
    length) or a pair (first blocks, period) (``dmpc.metric_first_blocks``,
    :func:`parse_metric_period`); every pass end must be a block end of each
    (:func:`jaxdmpc.many.pass_bounds` says which is not). ``kernels``:
    ``"xla"`` (those solves) and/or ``"fused"`` (:func:`fused_throughput`, once per metric
    period, with the sequential line search; ``"fused:tf32x3"`` with that product
    precision, ``"fused:highest:4"`` with 4 Triton warps a program:
    :func:`parse_fused_kernel`)."""
    check_kernels(kernels)
    periods = tuple(
        _schedule(m) for m in (metric_periods or ((cfg.metric_first_blocks, cfg.metric_period),))
    )
    for mp, passes in itertools.product(periods, pass_sets):
        pass_bounds(_with_period(cfg, mp), passes)  # before any compile
    rows = []
    for kern in kernels:  # in the order given: what is cut off by a time limit comes last
        if kern == "xla":
            combos = itertools.product(periods, methods, line_searches, pass_sets)
            _xla_throughput(cfg, combos, batch_sizes, repeats, ceil, rows, on_row)
            continue
        dot, warps = parse_fused_kernel(kern)
        for mp in periods:
            c = dataclasses.replace(_with_period(cfg, mp), line_search="sequential")
            fused_throughput(c, batch_sizes, repeats, ceil, rows, on_row, dot, warps)
    return rows


def parse_metric_period(spec: str):
    """``"K"`` -> K (blocks of K iterations); ``"F1,...,Fm,K"`` -> ((F1, ..., Fm), K): first
    blocks of F1, ..., Fm, then K (``dmpc.metric_first_blocks``, ``dmpc.metric_period``);
    anything else a ConfigError."""
    parts = spec.split(",")
    if 1 <= len(parts) <= 1 + MAX_FIRST_BLOCKS and all(
        x.strip().isdigit() and int(x) > 0 for x in parts
    ):
        vals = tuple(int(x) for x in parts)
        return vals[0] if len(vals) == 1 else (vals[:-1], vals[-1])
    raise ConfigError(
        "--metric-periods",
        spec,
        f"K or F1,...,Fm,K: positive integers (the first blocks, at most {MAX_FIRST_BLOCKS}, "
        "then the period)",
    )


def _schedule(m) -> tuple[tuple[int, ...], int]:
    """A ``metric_periods`` entry as (first blocks, period)."""
    first, period = ((), m) if isinstance(m, int | np.integer) else m
    if isinstance(first, int | np.integer):  # (F, K)
        first = (first,)
    return tuple(int(b) for b in first), int(period)


def _period_label(row) -> str:
    """A row's metric schedule: the period, ``F1,...,Fm,K`` with first blocks of their own
    (rows of 2026-12-24 have ``metric_first_period``, the first block's length)."""
    first = row.get("metric_first_blocks")
    if first is None:
        f = row.get("metric_first_period", row["metric_period"])
        first = [] if f == row["metric_period"] else [f]
    return ",".join(str(x) for x in (*first, row["metric_period"]))


def _with_period(cfg: DMPCConfig, mp) -> DMPCConfig:
    first, period = _schedule(mp)
    return dataclasses.replace(cfg, metric_period=period, metric_first_blocks=first)


EST_BASIS = (
    "the solve's XLA count (loop bodies once: set-up, end, one metric refresh, one iteration) "
    "+ (executed blocks - 1) x one metric refresh + (executed iterations - 1) x one iteration, "
    "each line search's loop counted once (one trial)"
)


PIECE_WIDTH = 65536  # instances at most in piece_costs' programs (its counts are per instance)


def piece_costs(c: DMPCConfig, batch) -> tuple[dict, dict]:
    """XLA's count per instance of one metric refresh (:func:`dual_decomposition._metrics_at`,
    the height-tracking Hessian given) and of one iteration (``_iterate``, each line search's
    loop body once), vmapped over ``batch`` (one chunk's width: vmapping more on the CPU is
    the batched-LAPACK deadlock of :mod:`jaxdmpc.batching`)."""
    from .. import preconditioning as pc

    n = jax.tree.leaves(batch)[0].shape[0]
    s0 = jax.vmap(lambda p: dd.init_state(c, p))(batch)
    Hz = jax.vmap(lambda p: pc.height_tracking_hessian(c, p))(batch)
    refresh = jax.vmap(lambda p, s, h: dd._metrics_at(c, p, s, h))
    mt = refresh(batch, s0, Hz)
    step = jax.vmap(lambda p, m, s: dd._iterate(c, p, m, s)[0])
    out = []
    for f, args in ((refresh, (batch, s0, Hz)), (step, (batch, mt, s0))):
        cost = roofline.xla_cost(jax.jit(f).lower(*args).compile())
        out.append({k: v / n for k, v in cost.items()})
    return out[0], out[1]


def estimate_per_solve(whole, refresh, iteration, executed, blocks) -> float:
    """:data:`EST_BASIS`: XLA counts a loop's body once, so the solve's own count is its
    set-up and end with one block's metric refresh and one iteration; the rest of the work
    is the further blocks' refreshes and iterations a batch executed (a vmapped loop runs
    every instance as long as its slowest: ``executed`` iterations and ``blocks`` metric
    blocks a solve, :func:`executed_work`)."""
    return whole + max(blocks - 1.0, 0.0) * refresh + max(executed - 1.0, 0.0) * iteration


def _xla_throughput(cfg, combos, batch_sizes, repeats, ceil, rows, on_row):
    """:func:`throughput`'s rows of the vmapped solves, one per (metric period, preview
    method, line search, passes) of ``combos`` and batch size."""
    for mp, method, ls, passes in combos:
        c = dataclasses.replace(_with_period(cfg, mp), preview_method=method, line_search=ls)
        chunk = default_chunk()
        fn = chunked_vmap(lambda p, c=c: _solve_u_it(c, p), chunk)
        for b in batch_sizes:
            batch = random_pushed_problems(c, b, seed=b)
            f = jax.jit(fn).lower(batch).compile()
            width = counted_width(b, chunk)
            cost = {k: v / width for k, v in roofline.xla_cost(f).items()}
            _, it, ev, ev_max, conv = (np.asarray(x) for x in f(batch))
            if passes:
                many = functools.partial(_many_u, c, passes=tuple(passes))
                t = _median_time(many, batch, repeats=max(3, repeats // 4))
            else:
                t = _median_time(f, batch, repeats=max(3, repeats // 4))
            executed, blocks = executed_work(c, it, passes, chunk)
            # the pieces' counts per instance do not depend on the batch: at most
            # PIECE_WIDTH instances (at batch 786432 their eager refresh beside the solve's
            # buffers ran an H100 out of memory, 2026-12-25)
            w = min(width, PIECE_WIDTH)
            refresh, iteration = piece_costs(c, jax.tree.map(lambda x, w=w: x[:w], batch))
            fl, by = (
                estimate_per_solve(cost[k], refresh[k], iteration[k], executed, blocks)
                for k in ("flops", "bytes")
            )
            rows.append(
                {
                    "method": method,
                    "line_search": ls,
                    "metric_period": c.metric_period,
                    "metric_first_blocks": list(c.metric_first_blocks),
                    "passes": list(passes),
                    "executed_iterations_per_solve": executed,
                    "executed_blocks_per_solve": blocks,
                    **_timing_fields(b, t, it),
                    "mean_line_search_evals_per_iteration": float(np.sum(ev) / max(np.sum(it), 1)),
                    "max_line_search_evals_in_one_iteration": int(np.max(ev_max)),
                    # solve_many's passes give vmap(solve)'s result (tests/test_many.py)
                    "not_converged": int(np.sum(~conv)),
                    "xla_flops_per_solve_loop_body_once": cost["flops"],
                    "xla_bytes_per_solve_loop_body_once": cost["bytes"],
                    "xla_flops_per_metric_refresh": refresh["flops"],
                    "xla_bytes_per_metric_refresh": refresh["bytes"],
                    "xla_flops_per_iteration": iteration["flops"],
                    "xla_bytes_per_iteration": iteration["bytes"],
                    "est_basis": EST_BASIS,
                    "est_flops_per_solve": fl,
                    "est_bytes_per_solve": by,
                    **roofline.fractions(fl, by, b / t, ceil),
                }
            )
            if on_row is not None:
                on_row(rows)
    return rows


def main(
    out: str = "bench_solver.json",
    batch_sizes=None,
    repeats: int = 20,
    ipopt: bool = True,
    methods=("cumsum", "dense"),
    line_searches=("ray",),
    pass_sets=((),),
    metric_periods=None,
    kernels=("xla",),
) -> dict:
    cfg = DMPCConfig()
    check_kernels(kernels)  # before the ceilings' measurement
    if batch_sizes is None:
        gpu = jax.default_backend() != "cpu"
        batch_sizes = [1024, 8192, 65536, 262144] if gpu else [1, 16, 64, 256, 1024]
    result = {
        "benchmark": "solver",
        # IPOPT's and one solve's timings are medians of this many calls, the batches' of
        # max(3, repeats // 4)
        "repeats": repeats,
        "date": datetime.date.today().isoformat(),
        "machine": machine(),
        "config": dataclasses.asdict(cfg),
    }
    print(
        f"# jaxdmpc bench solver on {result['machine']['device']} "
        f"({result['machine']['platform']}), jax {jax.__version__}"
    )
    print(
        f"# problem (11a): n_b={cfg.n_b} n_s={cfg.n_s} n_t={cfg.n_t} dt={cfg.dt} "
        f"scheme={cfg.scheme} max_iter={cfg.max_iter}"
    )
    if ipopt:
        rows = compare_ipopt(cfg, repeats)
        result["ipopt"] = rows
        print(
            "\n| state | DMPC ms | IPOPT ms | speed-up | DMPC it | IPOPT it | gap (rel) "
            f"| IPOPT tol {IPOPT_LOOSE_TOL:g} ms | speed-up | it | its gap |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(
                f"| {r['state']} | {r['dmpc_ms']:.3f} | {r['ipopt_ms']:.3f} | "
                f"{r['speedup']:.1f}x | {r['dmpc_iterations']} | {r['ipopt_iterations']} | "
                f"{r['objective_gap_rel']:.1e} | {r['ipopt_loose_ms']:.3f} | "
                f"{r['speedup_loose']:.1f}x | {r['ipopt_loose_iterations']} | "
                f"{r['ipopt_loose_gap_rel']:.1e} |"
                + ("" if r["ipopt_succeeded"] else f" IPOPT: {r['ipopt_status']}")
                + ("" if r["ipopt_loose_succeeded"] else " loose IPOPT failed")
                + ("" if r["dmpc_converged"] else " DMPC: max_iter")
            )
        # medians over rows where both solvers met their own stopping tests (the
        # bound-active states need more than max_iter = 50 DMPC iterations: shown, not counted)
        good = [r["speedup"] for r in rows if r["ipopt_succeeded"] and r["dmpc_converged"]]
        result["median_speedup"] = float(np.median(good)) if good else None
        good = [
            r["speedup_loose"] for r in rows if r["ipopt_loose_succeeded"] and r["dmpc_converged"]
        ]
        result["median_speedup_loose"] = float(np.median(good)) if good else None
        result["max_abs_gap"] = float(np.max([abs(r["objective_gap_rel"]) for r in rows]))
        print(
            f"\nmedian speed-up {result['median_speedup'] or float('nan'):.1f}x (rows where "
            f"both converged; {result['median_speedup_loose'] or float('nan'):.1f}x against "
            f"IPOPT at tol {IPOPT_LOOSE_TOL:g}), max |gap| {result['max_abs_gap']:.1e}"
        )
    ceil = roofline.ceilings()
    result["ceilings"] = ceil
    print(
        f"\n# ceilings: bandwidth {ceil['bandwidth_bytes_per_s'] / 1e9:.0f} GB/s, float32 "
        f"matrix product {ceil['f32_flops_per_s'] / 1e12:.2f} TFLOP/s"
    )

    def save(rows):  # after every row: a run cut short keeps what it measured
        result["throughput"] = rows
        with open(out, "w") as f:
            json.dump(result, f, indent=2)

    rows = throughput(
        cfg, batch_sizes, methods, repeats, ceil, save, line_searches, pass_sets, metric_periods,
        kernels,
    )  # fmt: skip
    result["throughput"] = rows
    print(
        "\n| preview | line search | metric period | passes | batch | solves/s | us/solve "
        "| iterations (mean, max, executed) | not converged "
        "| line-search evals / iteration (mean, max) | % f32 rate | % bandwidth |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['method']} | {r['line_search']} | {_period_label(r)} "
            f"| {r['passes'] or '-'} | {r['batch']} "
            f"| {r['solves_per_s']:.4g} | {r['us_per_solve']:.2f} "
            f"| {r['mean_iterations']:.1f}, {r['max_iterations']}, "
            f"{r['executed_iterations_per_solve']:.1f} | {r.get('not_converged', '-')} "
            f"| {r['mean_line_search_evals_per_iteration']:.2f}, "
            f"{r['max_line_search_evals_in_one_iteration']} "
            f"| {100 * r['fraction_of_f32_rate']:.2f} "
            f"| {100 * r['fraction_of_bandwidth']:.2f} |"
        )
    if ipopt:
        best = min(r["us_per_solve"] for r in rows) * 1e-3
        # IPOPT's median over the states it solved (a failed solve's time is no reference)
        ok = [r["ipopt_ms"] for r in result["ipopt"] if r["ipopt_succeeded"]]
        ip = float(np.median(ok)) if ok else float("nan")
        result["batched_speedup_vs_ipopt"] = ip / best
        print(f"\nbest batched time per solve {best:.4f} ms: {ip / best:.0f}x IPOPT's median")
    with open(out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"\nwrote {out}")
    return result
