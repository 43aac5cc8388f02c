"""``jaxdmpc bench rollout``: closed-loop steps per second against plain MJX physics.

For each batch size B, in the same process and on the same device:

* **closed loop**: for each whole-body QP solver asked for (``--wbc-solvers``), B walking
  iCubs (pushed, each with its own push amplitude) under one planner's framework, ``rollout``
  of :mod:`jaxdmpc.sim.closed_loop` (whole-body QP every physics step, planner every planner
  period), ``T`` physics steps;
* **plain physics**: the same model, the same B, ``T`` calls of ``mjx.step`` in a
  ``lax.scan`` from the standing pose with zero controls held (no controller: the iCub's
  motors are torque motors, so the unactuated robot slumps onto its soles, the only bodies
  that collide with the floor; the same contacts and constraint solver as the walk's).

Both batches go through :func:`jaxdmpc.sim.closed_loop.rollout_batch` (one ``vmap`` on an
accelerator; one environment after another on the CPU, the deadlock guard). With
``--physics-impls warp``, plain physics also runs on MJX's Warp implementation
(:mod:`jaxdmpc.sim.warp_physics`, one ``vmap`` everywhere: Warp's batch is one call). Each
is compiled first (compile time reported apart), then timed over ``repeats`` calls; steps per second
count physics steps of all environments. XLA's cost analysis of each compiled program gives
FLOPs and bytes accessed per environment-step.
"""

from __future__ import annotations

import itertools
import json
import os
import platform
import time

import jax
import jax.numpy as jnp

from .. import gait, planners, wbc
from ..baselines import zmp_preview
from ..batching import MJX_CPU_CHUNK, counted_width, default_chunk
from ..errors import ConfigError
from ..linalg import (
    FACTORS,
    gpu_inverse_method,
    gpu_qr_method,
    gram_in_kernel,
    matmul_precision,
    resolved_factor,
    true_float32,
)
from ..problem import DMPCConfig, default_weights
from ..sim import closed_loop as cl
from . import roofline

PHYSICS_IMPLS = ("jax", "warp")


def run(
    batch_sizes=(1, 4),
    planner: str = "dmpc",
    duration: float = 0.2,
    repeats: int = 2,
    out: str | None = None,
    wbc_solvers=("nullspace",),
    physics_impls=("jax",),
    dmpc_kernels=("xla",),
) -> dict:
    """Run the benchmark; return (and write to ``out``) the table as a dict.

    ``wbc_solvers``: the whole-body QP solvers (``WBCConfig.solver``) to time, one closed-loop
    row each per batch size, all against the same plain-physics time of that batch;
    ``"admm:N"`` is ``solver="admm"`` with ``admm_iter=N``, ``"nullspace:N"`` the interior
    point with ``max_iter=N``; a suffix ``"/F"`` sets ``wbc.factor`` (``"nullspace/cholesky"``).

    ``physics_impls``: MJX implementations of the plain-physics rows. ``"jax"`` (always run:
    the closed loop's own implementation, the reference of its ratio) and ``"warp"`` (MuJoCo
    Warp through MJX, :mod:`jaxdmpc.sim.warp_physics`): the same model, start, controls and
    steps, timed in the same process; its final ``qpos`` is compared with the JAX one's.

    ``dmpc_kernels``: the ``dmpc.kernel`` values (``"xla"``, ``"fused"``) of the DMPC
    planner's closed-loop rows, one row each per solver and batch size."""
    # a bad name is a ConfigError (on planner, wbc_solvers, wbc.solver or wbc.admm_iter)
    # before any work
    planners.check("planner", planner)
    wcfgs = {name: _wbc_config(name) for name in wbc_solvers}
    impls = _physics_impls(physics_impls)
    sim = cl.SimConfig()
    dms = {k: DMPCConfig(kernel=k) for k in dmpc_kernels}  # a bad name: ConfigError here
    if planner != "dmpc" and list(dms) != ["xla"]:
        raise ConfigError("dmpc_kernels", list(dms), "['xla'] unless the planner is dmpc")
    dm = DMPCConfig()
    z_c = 0.53
    robot = cl.make_robot(sim, z_c)
    plan = gait.WalkPlan(step_width=0.15, n_steps=2, initial_double_support=0.1)
    sched = cl.make_schedule(plan, sim, dm, robot, duration, (), 1.0)
    T = int(sched.zmp.shape[0])
    w = default_weights(jnp.float32)
    gains = zmp_preview.design(sim.planner_period, z_c, 100, 1.0, 1e-6)

    def closed_with(wcfg, dmk):
        def closed(s):
            r = cl.rollout(planner, robot, sim, wcfg, dmk, w, s, z_c, zmp_gains=gains)
            return r.steps.com[-1], r.steps.fallen[-1]

        return closed

    d0 = cl.initial_data(robot)
    hold = jnp.zeros((robot.model.nu,), jnp.float32)  # zero torques (the module note)
    step = held_step(robot, hold)
    plain = held_physics(robot, d0, hold, T)

    ceil = roofline.ceilings()
    print(
        f"# ceilings on {ceil['device']}: bandwidth {ceil['bandwidth_bytes_per_s'] / 1e9:.0f} "
        f"GB/s, float32 matrix product {ceil['f32_flops_per_s'] / 1e12:.2f} TFLOP/s",
        flush=True,
    )
    data_bytes = roofline.tree_bytes(d0)  # one environment's mjx.Data

    def one_step(qpos):
        return step(d0.replace(qpos=qpos)).qpos

    dev = jax.devices()[0]
    rows: list[dict] = []
    result = {
        "benchmark": "rollout",
        "repeats": repeats,  # each time is the best of this many calls
        "planner": planner,
        # a plug-in's code (None for a built-in): the numbers are that code's
        "planner_source_digest": planners.source_digest(planner),
        "physics_dt": sim.physics_dt,
        "planner_period": sim.planner_period,
        "device": getattr(dev, "device_kind", str(dev)),
        "backend": jax.default_backend(),
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "jax": jax.__version__,
        "matmul_precision": matmul_precision(),
        "gpu_inverse": gpu_inverse_method(),  # batched SPD inverses on a GPU
        "gram_in_kernel": gram_in_kernel(),  # the interior point's Newton matrix, on a GPU
        "gpu_qr": gpu_qr_method(),  # the null space's batched QR on a GPU
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "ceilings": ceil,
        "rows": rows,
        "physics_impls": [],
        "date": time.strftime("%Y-%m-%d"),
    }
    for B in batch_sizes:
        amp = jnp.linspace(0.0, 20.0, B, dtype=jnp.float32)
        batch = jax.tree.map(lambda x, B=B: jnp.broadcast_to(x, (B,) + x.shape), sched)
        # each environment pushed sideways by its own constant force, every physics step (the
        # schedule's (B, T, 3) rows; one row broadcast over the steps is refused by rollout)
        side = amp[:, None, None] * jnp.asarray([0.0, 1.0, 0.0], jnp.float32)[None, None]
        batch = batch._replace(push=jnp.broadcast_to(side, batch.push.shape))
        qpos = jnp.broadcast_to(d0.qpos, (B,) + d0.qpos.shape)
        plain_c, c_ph = roofline.compile_only(cl.rollout_batch(plain), (qpos,))
        t_ph = roofline.best_time(plain_c, (qpos,), repeats)
        ph_rate = B * T / t_ph
        # XLA's count of ONE physics step (no scan around it; the constraint solver's loop
        # body counted once), per environment.
        # Per environment: over the environments one chunk holds (on the CPU, one: the
        # chunks' loop is counted once, batching.counted_width)
        width = counted_width(B, default_chunk(cpu_chunk=MJX_CPU_CHUNK))
        step_c = jax.jit(cl.rollout_batch(one_step)).lower(qpos).compile()
        step_cost = roofline.xla_cost(step_c)
        fl_step, by_step = step_cost["flops"] / width, step_cost["bytes"] / width
        if "warp" in impls:  # (not ``w``: the closed loop's closures read the weights ``w``)
            wr = _warp_row(robot, hold, T, qpos, plain_c(qpos), repeats)
            wr["jax_physics_steps_per_s"] = ph_rate
            wr["ratio_over_jax"] = wr["physics_steps_per_s"] / wr["jax_physics_steps_per_s"]
            # Warp's kernels have no XLA cost analysis: the row's roofline is the JAX
            # implementation's XLA count of a step done at Warp's rate (the same model, the
            # same solver options; an estimate of Warp's work, not a count of it), and the
            # state bytes (Data read and written once a step: the fewest a step can move)
            wr["physics_at_jax_xla_count"] = roofline.fractions(
                fl_step, by_step, wr["physics_steps_per_s"], ceil
            )
            wr["physics_state_traffic_fraction_of_bandwidth"] = (
                2 * data_bytes * wr["physics_steps_per_s"] / ceil["bandwidth_bytes_per_s"]
            )
            wx = wr["physics_at_jax_xla_count"]
            result["physics_impls"].append({"batch": B, **wr})
            _write(result, out)
            print(
                f"B={B:6d}  plain physics, MJX warp {wr['physics_steps_per_s']:10.1f} steps/s "
                f"({wr['ratio_over_jax']:.2f}x MJX jax's {wr['jax_physics_steps_per_s']:.1f}; "
                f"compile {wr['compile_s']:.0f} s + first call {wr['first_call_s']:.0f} s; "
                f"final qpos max |warp - jax| {wr['max_abs_qpos_diff_vs_jax']:.1e}; worlds "
                f"that overflowed Warp's capacities {wr['overflowed_worlds']}; at the JAX "
                f"implementation's XLA count {100 * wx['fraction_of_f32_rate']:.2f}% of f32 "
                f"rate, {100 * wx['fraction_of_bandwidth']:.1f}% of bandwidth; state traffic "
                f"{100 * wr['physics_state_traffic_fraction_of_bandwidth']:.1f}%)",
                flush=True,
            )
        for (solver, wcfg), (kern, dmk) in itertools.product(wcfgs.items(), dms.items()):
            fn = cl.rollout_batch(closed_with(wcfg, dmk))
            t_cl, c_cl, cost_cl = roofline.compile_and_time(fn, (batch,), repeats)
            cl_rate = B * T / t_cl
            row = {
                "batch": B,
                "wbc_solver": solver,
                "wbc_factor": wcfg.factor,
                "wbc_factor_ran": resolved_factor(wcfg.factor),
                "dmpc_kernel": kern,
                "steps": T,
                "closed_loop_steps_per_s": cl_rate,
                "physics_steps_per_s": ph_rate,
                "ratio_closed_over_physics": t_ph / t_cl,
                "closed_loop_s": t_cl,
                "physics_s": t_ph,
                "compile_closed_loop_s": c_cl,
                "compile_physics_s": c_ph,
                # XLA counts of the whole closed-loop program per environment: its loops'
                # bodies once, i.e. about one planner period with one physics step, one QP
                # iteration, one DMPC iteration: a lower bound on a planner period's work.
                "closed_loop_xla_flops_per_env_loop_bodies_once": cost_cl["flops"] / width,
                "closed_loop_xla_bytes_per_env_loop_bodies_once": cost_cl["bytes"] / width,
                "physics_xla_flops_per_env_step": fl_step,
                "physics_xla_bytes_per_env_step": by_step,
                "data_bytes_per_env": data_bytes,
                # Roofline of plain physics from XLA's per-step count (a lower bound: the
                # solver's loop body once) and from the state bytes (Data read and written
                # once per step: the fewest bytes a step can move).
                "physics": roofline.fractions(fl_step, by_step, ph_rate, ceil),
                "physics_state_traffic_fraction_of_bandwidth": 2
                * data_bytes
                * ph_rate
                / ceil["bandwidth_bytes_per_s"],
                "closed_loop_state_traffic_fraction_of_bandwidth": 2
                * data_bytes
                * cl_rate
                / ceil["bandwidth_bytes_per_s"],
            }
            rows.append(row)
            _write(result, out)  # after every row: a run cut short keeps what it measured
            print(
                f"B={B:6d}  {solver:9s} {kern:5s}  closed loop {cl_rate:10.1f} steps/s   "
                f"physics {ph_rate:10.1f} steps/s   ratio "
                f"{row['ratio_closed_over_physics']:.3f}   (compile {c_cl:.0f} s / {c_ph:.0f} s)"
                f"   physics: {row['physics']['fraction_of_f32_rate']:.2%} of f32 rate, "
                f"{row['physics']['fraction_of_bandwidth']:.2%} of bandwidth (XLA count)",
                flush=True,
            )
    _write(result, out)
    return result


def _physics_impls(names) -> tuple[str, ...]:
    """The asked-for MJX implementations, checked (ConfigError) before any work."""
    from ..sim import warp_physics

    for name in names:
        if name not in PHYSICS_IMPLS:
            raise ConfigError("physics_impls", name, f"one of {', '.join(PHYSICS_IMPLS)}")
    if "warp" in names:
        warp_physics.require()
    return tuple(names)


def _warp_row(robot, hold, T: int, qpos, qpos_jax, repeats: int) -> dict:
    """Plain physics on MJX's Warp implementation: steps/s, and its final qpos against the
    JAX implementation's (``qpos_jax``) for the same start and controls."""
    import numpy as np

    from ..sim import warp_physics

    B = int(qpos.shape[0])
    fn = warp_physics.held_rollout(robot.model, robot.qpos0, hold, T, n_worlds=B)
    compiled, t_compile = roofline.compile_only(fn, (qpos,))
    t0 = time.perf_counter()
    out, overflow = jax.block_until_ready(compiled(qpos))  # Warp builds its kernels here
    t_first = time.perf_counter() - t0
    t = roofline.best_time(compiled, (qpos,), repeats)
    diff = np.abs(np.asarray(out, np.float64) - np.asarray(qpos_jax, np.float64))
    return {
        "impl": "warp",
        "steps": T,
        "physics_steps_per_s": B * T / t,
        "physics_s": t,
        "compile_s": t_compile,
        "first_call_s": t_first,
        # after T held-torque steps the robots are collapsing (chaotic): a sanity check
        "max_abs_qpos_diff_vs_jax": float(np.max(diff)),
        "finite": bool(np.all(np.isfinite(np.asarray(out)))),
        # worlds whose contacts or constraint rows overflowed (0 for a valid timing)
        "overflowed_worlds": int(np.count_nonzero(np.asarray(overflow))),
        "naconmax": warp_physics.naconmax(B),
    }


def held_step(robot, hold):
    """One ``mjx.step`` (JAX implementation) of ``robot`` with ``hold`` as the controls."""
    from mujoco import mjx

    @true_float32  # as in the closed loop: the same products on both sides of the ratio
    def step(d):
        with jax.numpy_rank_promotion("allow"):
            return mjx.step(robot.mjx_model, d.replace(ctrl=hold))

    return step


def held_physics(robot, d0, hold, n_steps: int):
    """``qpos -> qpos``: the plain-physics reference, ``n_steps`` JAX-implementation steps from
    ``d0`` at ``qpos`` with ``hold`` held (one environment; batch with
    :func:`jaxdmpc.sim.closed_loop.rollout_batch`)."""
    step = held_step(robot, hold)

    def plain(qpos):
        d, _ = jax.lax.scan(
            lambda d, _: (step(d), None), d0.replace(qpos=qpos), None, length=n_steps
        )
        return d.qpos

    return plain


def _wbc_config(name: str) -> wbc.WBCConfig:
    """``"admm:40"`` -> ``WBCConfig(solver="admm", admm_iter=40)``; ``"nullspace:8"`` (or
    ``"qpax:8"``) -> that solver with ``max_iter=8`` interior-point iterations; a plain name ->
    its solver; a suffix ``"/F"`` sets ``factor=F`` (``"nullspace/cholesky"``,
    ``"admm:40/inverse"``: the two factorisations of :data:`jaxdmpc.linalg.FACTORS` timed in
    one run)."""
    allowed = (
        f"one of {', '.join(map(repr, wbc.SOLVERS))}, or 'SOLVER:N' with N a positive integer "
        "(ADMM or interior-point iterations), either followed by '/FACTOR' with FACTOR one of "
        + ", ".join(map(repr, FACTORS))
    )
    head, slash, factor = name.partition("/")
    extra = {}
    if slash:
        if factor not in FACTORS:
            raise ConfigError("wbc_solvers", name, allowed)
        extra["factor"] = factor
    solver, sep, iters = head.partition(":")
    if not sep:
        return wbc.WBCConfig(solver=solver, **extra)
    if solver not in wbc.SOLVERS or not (iters.isascii() and iters.isdecimal()):
        raise ConfigError("wbc_solvers", name, allowed)
    field = "admm_iter" if solver == "admm" else "max_iter"
    return wbc.WBCConfig(solver=solver, **{field: int(iters)}, **extra)


def _write(result: dict, out: str | None) -> None:
    if out:
        with open(out, "w") as f:
            json.dump(result, f, indent=2)
