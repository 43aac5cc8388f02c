"""Where the whole-body ADMM's setup goes: its parts timed alone, batched, on the default device.

Reproduces no paper figure; it is issue 5's profile, one level below
``experiments/profile_closed_loop.py``. That profile (H100, 2026-12-21, batch 8192) gave the
null-space ADMM (``admmqp.solve_eq_box``, 40 iterations) 24.5 ms per batched call, of which
21.1 ms at 0 iterations: the setup (elimination of the equalities, the reduced problem's
factorisation and iteration matrix, the recovery of x), not the loop. Here each part of that
setup is jitted alone over ``--batch`` copies of the standing whole-body QP and timed (best
of ``--repeats`` after a warm-up), with the candidates that replace its QR:

* the QR of the equality rows' transpose (74 x 18, complete) by ``jnp.linalg.qr`` (LAPACK on
  the CPU, cuSOLVER on a GPU) and by ``linalg.householder_qr`` (plain XLA reflections, the
  library's since 2026-12-21), its loops as while loops and unrolled;
* ``ipqp.null_space`` with either QR (the QR plus xp, Z^T Q Z, Z^T(Q xp + c));
* ``admmqp.solve_box``'s setup on the reduced QP (Cholesky of 56 rows, the inverse of its
  factor, products; before 2026-12-21 two triangular solves of 72 columns, timed beside it);
* the Cholesky and the 72-column triangular solves alone;
* ``admmqp.solve_eq_box`` at 0 and 40 iterations with either QR.

Prints a table, writes JSON (``--out``).

    python experiments/profile_admm_setup.py --batch 8192 --out profile_admm_setup.json
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import stage_timing

from jaxdmpc import admmqp, ipqp, linalg, wbc
from jaxdmpc.benchmarks.states import standing_wbc_inputs


def main(batch: int, repeats: int, out: str | None) -> dict:
    wcfg = wbc.WBCConfig()
    robot, _, meas0, tgt, q_post = standing_wbc_inputs(wcfg)
    f32 = jnp.float32
    with jax.numpy_rank_promotion("allow"):
        qp0 = wbc.build_qp(wcfg, robot.idx, meas0, tgt, q_post, jnp.asarray(0.5, f32))[0]
    form = wbc.admm_form(qp0, robot.idx.nu)  # (Q, c, A, b, C, lo, hi)
    Q, c, A, b, C, lo, hi = form
    unrolled = functools.partial(linalg.householder_qr, unroll=True)
    qrs = {"jnp.linalg.qr": ipqp.lapack_qr, "householder_qr": linalg.householder_qr,
           "householder_qr unrolled": unrolled}  # fmt: skip
    ns0 = ipqp.null_space(Q, c, A, b)
    Cz = C @ ns0.Z
    r = jnp.full((C.shape[0],), wcfg.admm_rho, f32)
    K0 = ns0.H + Cz.T @ (r[:, None] * Cz)

    shift = C @ ns0.xp
    lo_r, hi_r = lo - shift, hi - shift

    def setup_box(H, g, Cz, lo, hi):  # solve_box at 0 iterations: its setup and x
        return admmqp.solve_box(H, g, Cz, lo, hi, iters=0, rho=wcfg.admm_rho).x

    def setup_box_cho(H, Cz):  # solve_box's setup before 2026-12-21: two 72-column solves
        K = 0.5 * (H + H.T) + Cz.T @ (r[:, None] * Cz)
        Lk = jsl.cho_factor(K)
        P = jsl.cho_solve(Lk, Cz.T)
        return Cz @ P

    stages = {}
    for name, qr in qrs.items():
        stages[f"QR of A^T {A.shape[1]}x{A.shape[0]}, {name}"] = (
            linalg.true_float32(lambda A, f=qr: f(A.T)),
            (A,),
        )
        stages[f"ipqp.null_space, {name}"] = (
            functools.partial(ipqp.null_space, qr=qr),
            (Q, c, A, b),
        )
    stages[f"admmqp.solve_box, 0 iterations (Cholesky {K0.shape[0]}, L^-1, products)"] = (
        setup_box,
        (ns0.H, ns0.g, Cz, lo_r, hi_r),
    )
    stages[f"the same by cho_solve (Cholesky {K0.shape[0]}, two {Cz.shape[0]}-column solves)"] = (
        linalg.true_float32(setup_box_cho),
        (ns0.H, Cz),
    )
    stages[f"linalg.sweep_inverse {K0.shape[0]}x{K0.shape[0]} (plain XLA)"] = (
        linalg.sweep_inverse,
        (K0,),
    )
    stages[f"Cholesky {K0.shape[0]}x{K0.shape[0]}"] = (lambda K: jsl.cho_factor(K)[0], (K0,))
    L0 = jsl.cho_factor(K0)[0]
    stages[f"cho_solve {K0.shape[0]} rows, {Cz.shape[0]} columns"] = (
        lambda L, B: jsl.cho_solve((L, False), B),
        (L0, Cz.T),
    )
    for name, qr in qrs.items():
        for iters in (0, wcfg.admm_iter):
            stages[f"solve_eq_box, {iters} iterations, {name}"] = (
                lambda *f, it=iters, q=qr: (
                    admmqp.solve_eq_box(*f, iters=it, rho=wcfg.admm_rho, qr=q).x
                ),
                form,
            )
    rows = stage_timing.time_stages(stages, batch, repeats, out)
    dev = jax.devices()[0]
    print(f"# {getattr(dev, 'device_kind', dev)}, batch {batch}")
    print("| part | ms per batched call | XLA MFLOP / env | XLA MB / env |")
    print("|---|---|---|---|")
    for k, v in rows.items():
        print(f"| {k} | {1e3 * v['seconds']:.3f} | {v['flops_per_env'] / 1e6:.3f} | "
              f"{v['bytes_per_env'] / 1e6:.3f} |")  # fmt: skip
    result = {"device": getattr(dev, "device_kind", str(dev)), "jax": jax.__version__,
              "batch": batch, "stages": rows, "date": time.strftime("%Y-%m-%d")}  # fmt: skip
    stage_timing.write_json(out, result)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    main(a.batch, a.repeats, a.out)
