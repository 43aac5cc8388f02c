"""Where a closed-loop step's time goes: each stage of one planner period timed alone, batched.

Reproduces no paper figure; it is issue 5's profile. At batch B on the default device, each
stage of the DMPC framework's loop is jitted alone over B identical-shape environments
(standing iCub, default walk schedule) and timed (best of ``--repeats`` after a warm-up):

* ``mjx.step`` (plain physics, the reference of ``jaxdmpc bench rollout``);
* ``measure`` (CoM / sole / torso Jacobians, dynamics, contact forces);
* ``wbc.solve`` (builds and solves the 74-variable whole-body QP);
* ``dd.solve`` (one DMPC solve from the linear-MPC first guess, the paper's horizons);
* two parts of ``wbc.solve``, for the cost model of the QP: ``wbc.build_qp`` (the QP's
  matrices) and one batched Cholesky factorisation of the QP's size (the interior-point
  method runs two a iteration, plus triangular solves);
* the QP alone by qpax and by the null-space interior point of ``experiments/qp_variants.py``;
* ``wbc.solve`` with ``solver="admm"`` (the library's ADMM, ``wbc.admm_iter`` iterations)
  and the ADMM alone on the same form (``wbc.admm_form``) at ``admm_iter`` and at 0
  iterations (the elimination of the equalities, its factorisation, the iteration matrix
  and the recovery of x: the setup), so that the loop's cost is the difference. Before
  2026-12-16 afternoon the "candidate: ADMM" row ran the one-sided form (122 rows,
  ``qp_variants.admm``); before 2026-12-17 evening the equalities were rows (90 rows, 50
  iterations), now they are eliminated (72 rows, 40 iterations).

One planner period is ``substeps`` x (step + measure + QP) + one DMPC solve; the table gives
each stage's share of it (the two parts: their share of the same period), with XLA's FLOP
and byte counts (loop bodies once); the stage sum is given for both QP solvers. Prints a
table, writes JSON (``--out``).

    python experiments/profile_closed_loop.py --batch 8192 --out profile.json
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import jax.numpy as jnp
import qp_variants
import qpax
import stage_timing
from mujoco import mjx

from jaxdmpc import admmqp, wbc
from jaxdmpc import dual_decomposition as dd
from jaxdmpc.benchmarks.states import PUSHES, standing_wbc_inputs, walking_problem
from jaxdmpc.problem import DMPCConfig
from jaxdmpc.sim import closed_loop as cl
from jaxdmpc.sim import measure


def main(batch: int, repeats: int, out: str | None) -> dict:
    sim, dm, wcfg = cl.SimConfig(), DMPCConfig(), wbc.WBCConfig()
    robot, d0, meas0, tgt, q_post = standing_wbc_inputs(wcfg)
    f32 = jnp.float32
    prob = walking_problem(dm, PUSHES["nominal"])
    hold = jnp.zeros((robot.model.nu,), f32)
    m = robot.mjx_model

    def step(d):
        with jax.numpy_rank_promotion("allow"):
            return mjx.step(m, d.replace(ctrl=hold))

    def meas_fn(d):
        return measure.measure(robot.idx, d, d.qacc)

    def qp_fn(meas):
        return wbc.solve(wcfg, robot.idx, meas, tgt, q_post, jnp.asarray(0.5, f32)).tau

    acfg = wbc.WBCConfig(solver="admm")
    admm_key = f"wbc.solve, solver=admm ({acfg.admm_iter} iterations, cold)"

    def admm_qp_fn(meas):
        return wbc.solve(acfg, robot.idx, meas, tgt, q_post, jnp.asarray(0.5, f32)).tau

    def dmpc_fn(p):
        return dd.solve(dm, p).U

    def build_fn(meas):
        with jax.numpy_rank_promotion("allow"):
            return wbc.build_qp(wcfg, robot.idx, meas, tgt, q_post, jnp.asarray(0.5, f32))[0]

    def chol_fn(H):
        return jax.scipy.linalg.cho_factor(H)[0]

    def qpax_fn(qp):
        return qpax.solve_qp(*qp, solver_tol=1e-12, max_iter=wcfg.max_iter)[0]

    def ip_fn(qp):
        return qp_variants.nullspace_ip(*qp, iters=wcfg.max_iter).x

    def admm_alone(qp, iters):  # the library's form, as wbc.solve with solver="admm" runs it
        return admmqp.solve_eq_box(*wbc.admm_form(qp, robot.idx.nu), iters=iters,
                                   rho=wcfg.admm_rho).x  # fmt: skip

    qp0 = build_fn(meas0)
    n_qp = qp0.Q.shape[0]
    H0 = qp0.Q + qp0.G.T @ qp0.G + jnp.eye(n_qp, dtype=f32)

    stages = {
        "mjx.step": (step, d0),
        "measure": (meas_fn, d0),
        "wbc.solve": (qp_fn, meas0),
        "dd.solve": (dmpc_fn, prob),
        "wbc.build_qp": (build_fn, meas0),
        f"cholesky {n_qp}x{n_qp}": (chol_fn, H0),
        "qpax.solve_qp (the QP alone)": (qpax_fn, qp0),
        "candidate: null-space interior point": (ip_fn, qp0),
        f"ADMM alone (wbc.admm_form, {wbc.n_admm_rows(robot.idx)} rows), "
        f"{wcfg.admm_iter} iterations": (
            functools.partial(admm_alone, iters=wcfg.admm_iter),
            qp0,
        ),
        admm_key: (admm_qp_fn, meas0),
        "ADMM alone, 0 iterations (setup and recovery of x)": (
            functools.partial(admm_alone, iters=0),
            qp0,
        ),
    }
    in_period = ("mjx.step", "measure", "wbc.solve", "dd.solve")
    rows = stage_timing.time_stages({k: (f, (x,)) for k, (f, x) in stages.items()}, batch,
                                    repeats, out)  # fmt: skip
    n_sub = sim.substeps
    per = {k: v["seconds"] * (1 if k == "dd.solve" else n_sub) for k, v in rows.items()}
    total = sum(per[k] for k in in_period)
    dev = jax.devices()[0]
    print(f"# {getattr(dev, 'device_kind', dev)}, batch {batch}, {n_sub} physics steps a period")
    print("| stage | ms per batched call | share of a period | XLA MFLOP / env | XLA MB / env |")
    print("|---|---|---|---|---|")
    for k, v in rows.items():
        print(
            f"| {k} | {1e3 * v['seconds']:.3f} | {per[k] / total:.1%} | "
            f"{v['flops_per_env'] / 1e6:.3f} | {v['bytes_per_env'] / 1e6:.3f} |"
        )
    steps_per_s = batch * n_sub / total
    print(f"\nstage sum: {steps_per_s:.4g} closed-loop steps/s (no scan, no host work)")
    total_admm = total - per["wbc.solve"] + per[admm_key]
    admm_steps_per_s = batch * n_sub / total_admm
    print(f"stage sum with the ADMM QP: {admm_steps_per_s:.4g} closed-loop steps/s")
    result = {
        "device": getattr(dev, "device_kind", str(dev)),
        "jax": jax.__version__,
        "batch": batch,
        "substeps": n_sub,
        "stages": rows,
        # shares of the default period; the parts and the QP solvers' rows are not summed
        "share": {k: per[k] / total for k in per},
        "stage_sum_steps_per_s": steps_per_s,
        "stage_sum_steps_per_s_admm": admm_steps_per_s,
        "date": time.strftime("%Y-%m-%d"),
    }
    stage_timing.write_json(out, result)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    ap.add_argument("--matmul-precision", default="highest",
                    help="jax_default_matmul_precision of every stage (the library's own "
                         "default is true float32, jaxdmpc.linalg.true_float32)")  # fmt: skip
    a = ap.parse_args()
    jax.config.update("jax_default_matmul_precision", a.matmul_precision)
    main(a.batch, a.repeats, a.out)
