"""Is ADMM accurate enough for the whole-body QP? Issue 5's next lever, measured on the CPU.

Reproduces no paper figure. On the H100 the whole-body QP is three quarters of a closed-loop
period (BENCHMARKS.md, profile of 2026-12-16); the OSQP-style ADMM candidate of
``experiments/qp_variants.py`` costs 17.9 ms per batched call at batch 8192 for 50
iterations against the null-space interior point's 42.4 ms. This script says how many ADMM
iterations the controller would need: QPs rebuilt from a walking rollout (ZMP preview
framework, double and single support, a 1 cm CoM offset as in tests/test_closed_loop.py),
solved by quadprog (float64 active set, the reference), by ``jaxdmpc.ipqp`` (12
iterations, the default) and by ADMM at several iteration counts, all float32 but quadprog.
Errors: joint accelerations relative to the largest reference one, corner forces relative
to F0 = Mg/8, and the net contact wrench's force relative to F0. "warm" rows start ADMM from
the constraint values and multipliers of the QP one planner period (10 ms, five control
steps) earlier, solved by 400 ADMM iterations: a pessimistic stand-in for the closed loop's
warm start from the previous 2 ms step.

"ADMM" rows are the library's ``wbc.solver="admm"`` (:func:`jaxdmpc.admmqp.solve_eq_box` on
``wbc.admm_form``): the equalities eliminated first (x = x_p + Z u, as ``jaxdmpc.ipqp``
does), then the ADMM on u with the inequality rows alone (each torque limit one two-sided
row), at step ``--rho``. "equalities as rows" rows are the form before 2026-12-17: the
equalities kept as rows of C with ``EQ_SCALE`` times the step, at 0.1, whose float32
Cholesky floors the error at qdd 3.3e-3 (its float64 setup reaches 7.8e-6; BENCHMARKS.md);
one row gives the form before 2026-12-16 (two one-sided rows a torque limit).

    python experiments/wbc_admm_accuracy.py [--iters 25 50 100 200 400] [--ip-iters 12]
        [--rho 0.03] [--factor auto] [--kernel] [--out FILE]

``--factor`` is ``wbc.factor`` for the interior point and the library's ADMM: "inverse" is a
GPU's path under "auto" (the explicit inverse of each SPD system); with ``--kernel`` that
inverse is the Pallas kernel of ``jaxdmpc.gpu_inverse`` itself, in Pallas' interpreter: the
kernel's own code (its order of operations, not a GPU's rounding), on the CPU.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from jaxdmpc import admmqp, gait, gpu_inverse, gpu_qr, ipqp, linalg, wbc
from jaxdmpc.baselines import zmp_preview
from jaxdmpc.benchmarks.states import rollout_wbc_inputs
from jaxdmpc.problem import DMPCConfig, default_weights
from jaxdmpc.sim import closed_loop as cl

Z_C = 0.53
WALK = gait.WalkPlan(step_width=0.15, n_steps=2, initial_double_support=0.4,
                     final_double_support=0.4)  # fmt: skip
DURATION = 2.4


def walking_qps(robot, instants):
    """{planner instant: (QP, contact mask)} rebuilt from one ZMP-preview walking rollout."""
    sim, cfg = cl.SimConfig(), wbc.WBCConfig()
    sch = cl.make_schedule(WALK, sim, DMPCConfig(), robot, DURATION, (), 1.0)
    gains = zmp_preview.design(sim.planner_period, Z_C, 100, 1.0, 1e-6)
    roll = jax.jit(
        lambda w, s: cl.rollout(
            "zmp_preview",
            robot,
            sim,
            cfg,
            DMPCConfig(),
            w,
            s,
            Z_C,
            zmp_gains=gains,
            keep_frames=True,
        )  # fmt: skip
    )(default_weights(jnp.float32), sch)
    roll = jax.tree.map(np.asarray, roll)
    out = {}
    for j in instants:
        meas, tgt, q_post = rollout_wbc_inputs(robot, roll, sch, j)
        with jax.numpy_rank_promotion("allow"):
            qp, mask, _ = wbc.build_qp(cfg, robot.idx, meas, tgt, q_post, 0.5)
        out[j] = (qp, np.asarray(mask))
    return out


def stacked_form(qp, nu):
    """``wbc.admm_form`` before 2026-12-17, for :func:`jaxdmpc.admmqp.solve_box`: the
    equalities as the first rows of C (``lo = hi = b``), then the inequality rows."""
    Q, c, A, b, C, lo, hi = wbc.admm_form(qp, nu)
    rows = jnp.concatenate([A, C]), jnp.concatenate([b, lo]), jnp.concatenate([b, hi])
    return Q, c, *rows


def errors(idx, qp, mask, x, x_ref):
    nv, F0 = idx.nv, 1.0  # forces are scaled by F0 in the QP's variables
    qdd_err = np.max(np.abs(x[:nv] - x_ref[:nv])) / np.max(np.abs(x_ref[:nv]))
    m = np.repeat(mask.astype(float), 12)
    f, fr = x[nv : nv + 24] * m, x_ref[nv : nv + 24] * m
    f_err = np.max(np.abs(f - fr)) / F0
    net = np.abs(f.reshape(8, 3).sum(0) - fr.reshape(8, 3).sum(0)).max() / F0
    viol = float(np.max(np.asarray(qp.G, np.float64) @ x - np.asarray(qp.h, np.float64)))
    return {"qdd": float(qdd_err), "force": float(f_err), "net_force": float(net),
            "max_violation": max(viol, 0.0)}  # fmt: skip


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, nargs="+", default=[25, 50, 100, 200, 400])
    ap.add_argument("--ip-iters", type=int, nargs="+", default=[wbc.WBCConfig().max_iter],
                    help="interior-point iteration counts (wbc.max_iter) to compare")  # fmt: skip
    ap.add_argument("--ip-residuals", nargs="+", default=["tracked"], choices=ipqp.RESIDUALS,
                    help="the interior point's residuals (ipqp.solve_qp's residuals)")  # fmt: skip
    ap.add_argument("--rho", type=float, default=wbc.WBCConfig().admm_rho,
                    help="the library ADMM's step (wbc.admm_rho)")  # fmt: skip
    ap.add_argument("--instants", type=int, nargs="+",
                    default=[10, 40, 60, 80, 100, 120, 140, 160, 200])  # fmt: skip
    ap.add_argument("--factor", default="auto", choices=linalg.FACTORS,
                    help="wbc.factor of the interior point and the library's ADMM")  # fmt: skip
    ap.add_argument("--kernel", action="store_true",
                    help="with --factor inverse: the Pallas kernel (interpreted)")  # fmt: skip
    ap.add_argument("--qr-kernel", action="store_true",
                    help="the null space's QR by gpu_qr's kernel (interpreted)")  # fmt: skip
    ap.add_argument("--out", default="experiments/results/wbc_admm_accuracy.json")
    args = ap.parse_args(argv)
    if args.qr_kernel:  # as JAXDMPC_GPU_QR=pallas on a GPU, the kernel's own code

        def qr_kernel(A, unroll=False):
            Q, R = gpu_qr.batched_householder_qr(A[None], interpret=True)
            return Q[0], R[0]

        ipqp.householder_qr = qr_kernel
    if args.kernel:
        if args.factor != "inverse":
            ap.error("--kernel needs --factor inverse")

        library_inverse = linalg.spd_inverse

        def kernel(M, jitter=linalg.JITTER, mean_diag=None):
            if M.shape[-1] > gpu_inverse.MAX_N:  # as on a GPU: cuSOLVER above the kernel's size
                return library_inverse(M, jitter, mean_diag)
            md = None if mean_diag is None else jnp.reshape(mean_diag, (1,))
            return gpu_inverse.batched_spd_inverse(M[None], jitter, md, interpret=True)[0]

        linalg.spd_inverse = admmqp.spd_inverse = kernel
    factor = args.factor
    robot = cl.make_robot(cl.SimConfig(), Z_C)
    # each instant's QP and the one a planner period before it (its warm start), one rollout
    every = walking_qps(robot, sorted({k for j in args.instants for k in (j - 1, j)}))
    qps = [(j, *every[j]) for j in args.instants]
    nu = robot.idx.nu

    def lib(q, **kw):  # the library's form (wbc.admm_form, null space of the equalities)
        return admmqp.solve_eq_box(
            *wbc.admm_form(wbc.QP(*q), nu), rho=args.rho, factor=factor, **kw
        )

    def stacked(q, **kw):  # the equalities as rows (before 2026-12-17)
        return admmqp.solve_box(*stacked_form(wbc.QP(*q), nu), **kw)

    def prev(f):  # the warm start: 400 iterations on the QP a planner period earlier
        return jax.jit(lambda q: f(q, iters=400)[1:3])

    starts = (prev(lib), prev(stacked), prev(lambda q, **kw: admmqp.solve_stacked(*q, **kw)))
    warm = [tuple(f(tuple(every[j - 1][0])) for f in starts) for j in args.instants]
    solvers = {
        f"nullspace IP, {n} iterations" + ("" if r == "tracked" else f", {r} residuals"): jax.jit(
            lambda q, n=n, r=r: ipqp.solve_qp(*q, iters=n, factor=factor, residuals=r)[0]
        )
        for n in args.ip_iters
        for r in args.ip_residuals
    }
    ips = set(solvers.values())
    for n in args.iters:
        solvers[f"ADMM, {n} iterations"] = jax.jit(lambda q, w, n=n: lib(q, iters=n))
        solvers[f"ADMM warm, {n} iterations"] = jax.jit(
            lambda q, w, n=n: lib(q, iters=n, warm=w[0])
        )
    for n in args.iters:
        solvers[f"ADMM, equalities as rows, {n} iterations"] = jax.jit(
            lambda q, w, n=n: stacked(q, iters=n)
        )
        solvers[f"ADMM, equalities as rows, warm, {n} iterations"] = jax.jit(
            lambda q, w, n=n: stacked(q, iters=n, warm=w[1])
        )
    # the form before 2026-12-16 (each torque limit as two one-sided rows), for comparison
    solvers["ADMM, equalities as rows, warm, 50 iterations, one-sided rows"] = jax.jit(
        lambda q, w: admmqp.solve_stacked(*q, iters=50, warm=w[2])
    )
    rows = []
    for (j, qp, mask), w in zip(qps, warm, strict=True):
        x_ref = wbc.solve_reference(qp)
        for name, fn in solvers.items():
            is_ip = fn in ips
            out = fn(tuple(qp)) if is_ip else fn(tuple(qp), w)
            x = np.asarray(out if is_ip else out.x, np.float64)
            e = errors(robot.idx, qp, mask, x, x_ref)
            if not is_ip:  # the residuals the controller's convergence test reads
                e |= {"r_prim": float(out.r_prim), "r_dual": float(out.r_dual)}
            rows.append({"instant_s": j * cl.SimConfig().planner_period, "support":
                         int(mask.sum()), "solver": name, **e})  # fmt: skip
    print(
        f"# {len(qps)} walking QPs ({sum(int(m.sum()) == 1 for _, _, m in qps)} single "
        "support), max over them; errors relative to quadprog (float64)"
    )
    print("| solver | qdd (rel. to max qdd) | corner forces (/F0) | net force (/F0) "
          "| max inequality violation | r_prim, r_dual |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    summary = {}
    for name in solvers:
        r = [x for x in rows if x["solver"] == name]
        keys = ("qdd", "force", "net_force", "max_violation", "r_prim", "r_dual")
        s = {k: max(x.get(k, 0.0) for x in r) for k in keys}
        summary[name] = s
        print(
            f"| {name} | {s['qdd']:.1e} | {s['force']:.1e} | {s['net_force']:.1e} "
            f"| {s['max_violation']:.1e} | {s['r_prim']:.1e}, {s['r_dual']:.1e} |"
        )
    with open(args.out, "w") as f:
        json.dump({"device": jax.devices()[0].device_kind, "factor": factor,
                   "kernel": args.kernel, "rows": rows, "max": summary}, f, indent=2)  # fmt: skip
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
