"""Command line: ``jaxdmpc run | sweep | bench | plot | config``.

* ``jaxdmpc run [CONFIG] [--set key=value ...] [--out DIR]``: the main job on a scenario
  (default: the embedded one), see :mod:`jaxdmpc.comparison`.
* ``jaxdmpc bench solver [--out FILE]``: DMPC against CasADi + IPOPT, and batched throughput.
* ``jaxdmpc bench rollout [--batch-sizes B ...] [--planner P]``: closed-loop MJX steps per
  second against plain MJX physics of the same model and batch, in the same run.
* ``jaxdmpc plot convergence [CONFIG] [--push VX VY] [--out PNG]``: Fig. 5-6 for one state.
* ``jaxdmpc config [CONFIG] [--set ...]``: print the resolved configuration as TOML.
"""

from __future__ import annotations

import argparse
import os
import sys

from .errors import JaxdmpcError

# = jaxdmpc.config.PLANNERS (tests/test_cli.py), spelled out: parsing imports no jax
PLANNERS = ("dmpc", "zmp_preview", "linear_mpc", "constrained_mpc")


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "config",
        nargs="?",
        default=None,
        help="scenario TOML (default: the embedded default scenario)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set dmpc.n_s=12 (repeatable)",
    )


def _mm(v) -> str:
    """A length in m as mm for the console; '-' where it was not measured (None)."""
    from .metrics import fmt

    return fmt(v, "6.2f", 1000.0).rjust(6)


def _cmd_run(args) -> int:
    from . import comparison
    from .config import load_config

    cfg = load_config(args.config, args.overrides)
    summary = comparison.run(cfg, args.out, progress=not args.no_progress)
    print(f"wrote {os.path.join(args.out, 'report.md')} and summary.json")
    width = max(12, *map(len, summary["metrics"]))
    for planner, m in summary["metrics"].items():
        print(
            f"  {planner:{width}s} CoP RMS {_mm(m['cop_rms'])} mm  critical "
            f"{_mm(m['cop_rms_critical'])} mm  max nu {m['nu_max']:.3f}  "
            f"CoM height range {1000 * m['com_height_range']:.1f} mm" + _alarms(m)
        )
    return 0


# counts of a run's metrics that say a controller failed, and how the console names them
_FAILURE_COUNTS = (
    ("solver_nonfinite_steps", "non-finite plans"),
    ("planner_failed_calls", "failed planner calls"),
    ("wbc_failed_steps", "failed whole-body QP steps"),
    ("contact_lost_steps", "steps without ground contact (reduced model)"),
)


def _alarms(m: dict) -> str:
    """What the console line of a run must not hide: a fall, a rollout stopped by
    non-finite physics, non-finite metrics (a '-' in the columns means not measured, not
    NaN), controller failures and the reduced model's lost contact (the counts in
    summary.json)."""
    out = []
    if m.get("fallen"):
        out.append(f"FELL at {m['fall_time']:.2f} s")
    if m.get("stopped"):
        out.append("STOPPED (non-finite physics)")
    if m.get("finite") is False:
        out.append("NON-FINITE values")
    out += [f"{m[key]} {what}" for key, what in _FAILURE_COUNTS if m.get(key)]
    return "".join(f"  {a}" for a in out)


def _passes(text: str) -> tuple[int, ...]:
    """``--passes`` value: "none" or comma-separated iteration counts."""
    from .errors import ConfigError

    if text == "none":
        return ()
    try:
        return tuple(int(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(
            "--passes", text, '"none" or comma-separated integers, e.g. 12,24'
        ) from None


def _cmd_bench(args) -> int:
    from .errors import ConfigError

    if args.repeats is None:  # each benchmark's own default: a rollout call takes seconds
        args.repeats = 5 if args.what == "rollout" else 20
    if args.repeats < 1:
        raise ConfigError("--repeats", args.repeats, "an integer >= 1")
    for b in args.batch_sizes or ():
        if b < 1:
            raise ConfigError("--batch-sizes", b, "integers >= 1")
    if args.matmul_precision != "library":
        import jax

        jax.config.update("jax_default_matmul_precision", args.matmul_precision)
    if args.what == "rollout":
        from .benchmarks import rollout

        flags = {"scenario.duration": ("--duration", args.duration),
                 "planner": ("--planner", args.planner)}  # fmt: skip
        try:
            rollout.run(
                batch_sizes=args.batch_sizes or (1, 4),
                planner=args.planner,
                duration=args.duration,
                repeats=args.repeats,
                out=args.out or "bench_rollout.json",
                wbc_solvers=tuple(args.wbc_solvers),
                physics_impls=tuple(args.physics_impls),
                dmpc_kernels=tuple(args.dmpc_kernels),
            )
        except ConfigError as e:  # the flag the user wrote, not the config key it sets
            if e.field not in flags:
                raise
            raise ConfigError(*flags[e.field], e.allowed) from None
        return 0
    from .benchmarks import solver

    if args.what == "solver":
        solver.main(
            out=args.out or "bench_solver.json",
            batch_sizes=args.batch_sizes,
            repeats=args.repeats,
            ipopt=not args.no_ipopt,
            methods=args.methods,
            line_searches=args.line_searches,
            pass_sets=[_passes(v) for v in args.passes],
            metric_periods=None
            if args.metric_periods is None
            else [solver.parse_metric_period(m) for m in args.metric_periods],
            kernels=tuple(args.kernels),
        )
    return 0


def _check_distributed(args) -> None:
    """The multi-process flags: only with --distributed, and a count and an id that fit."""
    from .errors import ConfigError

    given = [f for f, v in (("--coordinator", args.coordinator),
                            ("--num-processes", args.num_processes),
                            ("--process-id", args.process_id)) if v is not None]  # fmt: skip
    if given and not args.distributed:
        raise ConfigError(given[0], getattr(args, given[0][2:].replace("-", "_")),
                          "only with --distributed (a multi-process sweep)")  # fmt: skip
    n, i = args.num_processes, args.process_id
    if n is not None and n < 1:
        raise ConfigError("--num-processes", n, "an integer >= 1")
    if i is not None and (i < 0 or (n is not None and i >= n)):
        bound = f" and < --num-processes = {n}" if n is not None else ""
        raise ConfigError("--process-id", i, f"an integer >= 0{bound}")


def _cmd_sweep(args) -> int:
    _check_distributed(args)
    if args.out is not None and os.path.exists(args.out) and not os.path.isdir(args.out):
        from .errors import ConfigError

        raise ConfigError("--out", args.out, "a folder (new or a sweep's); this is a file")
    # jax.distributed first: before anything (a config's arrays) starts JAX's backends.
    if args.distributed:
        import jax

        # On a cluster (SLURM, Open MPI, Cloud TPU) every argument is detected when omitted.
        kw = {k: v for k, v in (("coordinator_address", args.coordinator),
                                ("num_processes", args.num_processes),
                                ("process_id", args.process_id)) if v is not None}  # fmt: skip
        jax.distributed.initialize(**kw)
    from .sweep import load_sweep, run_sweep

    sw = load_sweep(args.sweep, args.overrides)
    summary = run_sweep(sw, args.out or os.path.join("sweeps", sw.name), resume=args.resume,
                        progress=not args.no_progress)  # fmt: skip
    if "rollouts" not in summary:  # a non-primary process of a distributed sweep
        return 0
    out = args.out or os.path.join("sweeps", sw.name)
    print(f"wrote {out}/results.csv, summary.json, report.md: {summary['rollouts']} rollouts, "
          f"{summary['rollouts_per_s'] or 0:.3g} rollouts/s")  # fmt: skip
    if summary.get("mu_min"):
        from .sweep_report import format_mu_min, format_spread

        lowest = min(summary["axes"]["mu"])  # the grid's frictions, as the report reads them
        for planner, d in summary["mu_min"].items():
            cells = (f"amp {a}: {format_mu_min(v, lowest)}" for a, v in d.items())
            print(f"  mu_min {planner:12s} " + "  ".join(cells))
        for planner, d in (summary.get("mu_min_spread") or {}).items():
            cells = (f"amp {a}: {format_spread(c, lowest)}" for a, c in d.items())
            print(f"  mu_min of each push_jitter replicate, {planner}: " + "  ".join(cells))
    return 0


def _cmd_plot(args) -> int:
    if args.what != "convergence":
        from .errors import ConfigError
        from .sweep_report import plot

        for need in ("results.csv", "summary.json"):
            if not os.path.isfile(os.path.join(args.what, need)):
                raise ConfigError(
                    "plot", args.what, f"'convergence' or a sweep folder (it has no {need}: "
                    "a sweep writes both when it finishes)",
                )  # fmt: skip
        for path in plot(args.what):
            print(f"wrote {path}")
        return 0
    import jax.numpy as jnp
    import numpy as np

    from . import dual_decomposition as dd
    from . import gait, plotting
    from .config import load_config
    from .errors import ConfigError
    from .problem import make_problem

    cfg = load_config(args.config, args.overrides)
    dmpc = cfg.dmpc
    ref = gait.zmp_reference(cfg.walk, dmpc.dt)
    end = (len(ref.t) - 1) * dmpc.dt
    if not 0.0 <= args.time <= end:
        raise ConfigError("--time", args.time, f"a walk time in [0, {end:g}] s")
    k = int(round(args.time / dmpc.dt))
    window = gait.preview_window(jnp.asarray(ref.zmp, jnp.float32), k, dmpc.n_preview)
    c0 = np.zeros((3, 2))
    c0[0] = ref.zmp[k]
    c0[1] = np.asarray(args.push)
    p = make_problem(
        dmpc, c0, [cfg.scenario.com_height, 0.0, 0.0], window, weights=cfg.weights.to_weights()
    )
    sol = dd.solve_jit(dmpc, p)
    path = plotting.convergence(
        sol.log,
        args.out,
        int(sol.iterations),
        title=f"state at t = {k * dmpc.dt:.2f} s, push v = {args.push}"
        f" m/s: {int(sol.iterations)} iterations",
    )
    print(f"wrote {path}: {int(sol.iterations)} iterations, converged={bool(sol.flags.converged)}")
    return 0


def _cmd_config(args) -> int:
    from .config import dump_toml, load_config

    sys.stdout.write(dump_toml(load_config(args.config, args.overrides)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="jaxdmpc", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run the main job (pushed walk, DMPC against baselines)")
    _add_config_args(r)
    r.add_argument("--out", default="out", help="output folder (default: out)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(func=_cmd_run)

    b = sub.add_parser("bench", help="benchmarks that print a table and write JSON")
    b.add_argument("what", choices=["solver", "rollout"], help="which benchmark")
    b.add_argument("--out", default=None, help="JSON file to write (bench_<what>.json)")
    b.add_argument("--planner", default="dmpc", metavar="PLANNER",
                   help="rollout: the framework of the closed loop, " + ", ".join(PLANNERS)
                   + " or a plug-in's import spec (pkg.mod:NAME, path/file.py:NAME)")  # fmt: skip
    b.add_argument("--duration", type=float, default=0.2,
                   help="rollout: simulated seconds per environment")  # fmt: skip
    b.add_argument(
        "--batch-sizes",
        type=int,
        nargs="+",
        default=None,
        help="batch sizes of the throughput table (default depends on the device)",
    )
    b.add_argument("--wbc-solvers", nargs="+", default=["nullspace"], metavar="SOLVER",
                   help="rollout: whole-body QP solvers to time (wbc.solver: qpax, nullspace, "
                   "admm; SOLVER:N for N iterations, e.g. admm:40, nullspace:8; a suffix "
                   "/F for wbc.factor F: auto, cholesky, inverse: nullspace/cholesky)")  # fmt: skip
    b.add_argument("--physics-impls", nargs="+", default=["jax"], metavar="IMPL",
                   help="rollout: MJX implementations of plain physics (jax, the closed "
                   "loop's and the ratio's; warp: MuJoCo Warp, needs jaxdmpc[warp])")  # fmt: skip
    b.add_argument("--dmpc-kernels", nargs="+", default=["xla"], metavar="KERNEL",
                   help="rollout: dmpc.kernel values of the DMPC closed loop to time (xla: "
                   "dual_decomposition.solve; fused: jaxdmpc.fused)")  # fmt: skip
    b.add_argument(
        "--repeats", type=int, default=None,
        help="timed repetitions per state (solver, default 20) or per batch (rollout, default 5)",
    )  # fmt: skip
    b.add_argument("--no-ipopt", action="store_true", help="skip the CasADi + IPOPT reference")
    b.add_argument(
        "--methods",
        nargs="+",
        default=["cumsum", "dense"],
        choices=["cumsum", "dense"],
        help="preview evaluations to compare",
    )
    b.add_argument(
        "--line-searches",
        nargs="+",
        default=["ray"],
        choices=["sequential", "parallel", "ray"],
        help="solver: the DMPC line searches to compare (dmpc.line_search)",
    )
    b.add_argument(
        "--passes",
        nargs="+",
        default=["none"],
        metavar="P",
        help="solver: batched solves in passes (jaxdmpc.many), each P a comma-separated list "
        "of pass ends, e.g. 12 or 12,24; none: one vmapped solve",
    )
    b.add_argument(
        "--metric-periods",
        nargs="+",
        default=None,
        metavar="K",
        help="solver: the dmpc.metric_period values to compare (iterations between metric "
        "refreshes; F1,...,Fm,K: first blocks of F1, ..., Fm, then K, "
        "dmpc.metric_first_blocks; default: the config's)",
    )
    b.add_argument(
        "--kernels",
        nargs="+",
        default=["xla"],
        metavar="KERNEL",
        help="solver: xla (vmapped dual_decomposition.solve, or --passes) and/or "
        "fused[:DOT][:WARPS] (jaxdmpc.fused: one Pallas program per solve on a GPU; DOT "
        "highest (default) or tf32x3, its matrix products in three TF32 passes; WARPS the "
        "Triton warps per program, default 8), e.g. fused fused:tf32x3 fused:highest:4",
    )
    b.add_argument(
        "--matmul-precision",
        default="library",
        choices=["library", "default", "tensorfloat32", "bfloat16", "float32"],
        help="float32 matrix products: library (true float32, jaxdmpc.linalg.true_float32), "
        "or a jax_default_matmul_precision (default: JAX's, TF32 on recent GPUs)",
    )
    b.set_defaults(func=_cmd_bench)

    p = sub.add_parser("plot", help="figures")
    p.add_argument(
        "what", help="'convergence' (Fig. 5-6 for one state) or a sweep output folder to redraw"
    )
    _add_config_args(p)
    p.add_argument("--time", type=float, default=2.0, help="walk time of the state, s")
    p.add_argument(
        "--push",
        type=float,
        nargs=2,
        default=(0.0, 0.3),
        metavar=("VX", "VY"),
        help="CoM velocity of the state, m/s",
    )
    p.add_argument("--out", default="convergence.png", help="PNG to write")
    p.set_defaults(func=_cmd_plot)

    w = sub.add_parser("sweep", help="a robustness sweep (grid of pushed walks), resumable")
    w.add_argument("sweep", help="sweep TOML file (configs/sweeps/)")
    w.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a key of the base scenario (repeatable)")  # fmt: skip
    w.add_argument("--out", default=None, help="output folder (default sweeps/<name>)")
    w.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    w.add_argument("--no-progress", action="store_true", help="no progress bar")
    w.add_argument("--distributed", action="store_true",
                   help="start jax.distributed (one process per host) and split every chunk "
                        "over the devices of all processes")  # fmt: skip
    w.add_argument(
        "--coordinator",
        default=None,
        metavar="HOST:PORT",
        help="with --distributed: process 0's address (detected on clusters)",
    )
    w.add_argument(
        "--num-processes",
        type=int,
        default=None,
        help="with --distributed: number of processes (detected on clusters)",
    )
    w.add_argument(
        "--process-id",
        type=int,
        default=None,
        help="with --distributed: this process's index (detected on clusters)",
    )
    w.set_defaults(func=_cmd_sweep)

    c = sub.add_parser("config", help="print the resolved configuration")
    _add_config_args(c)
    c.set_defaults(func=_cmd_config)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except JaxdmpcError as e:
        print(f"jaxdmpc: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
