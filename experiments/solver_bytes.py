"""Where a DMPC iteration's memory traffic goes: XLA's FLOP and byte counts, per instance, of
each part of one iteration of jaxdmpc.dual_decomposition, vmapped over a batch.

Reproduces no paper figure; it is issue 5's profile of the solver. On the H100 the batched
solver moved 711 KB per instance per loop body (bench solver, 2026-12-15) and was bound by
memory once counted by the iterations it executed. Here each part is compiled alone on the
default backend (vmapped over ``--batch`` random pushed states) and XLA's cost analysis is
divided by the batch:

* ``iterate``: one whole iteration (both subproblem steps with their line searches, dual step);
* ``J_b`` / ``J_s`` value and gradient (the start of each step) and value alone (one trial);
* the balance and slippage directions (the metrics applied to a gradient);
* ``metrics``: the refresh at the start of every block of ``metric_period`` iterations.

Counts of the CPU backend differ from the GPU's (other fusions), so read them as shares.

    python experiments/solver_bytes.py [--batch 256] [--out FILE]
"""

from __future__ import annotations

import argparse
import json

import jax

import jaxdmpc as jd
from jaxdmpc import dual_decomposition as dd
from jaxdmpc import preconditioning
from jaxdmpc.benchmarks import roofline
from jaxdmpc.benchmarks.states import random_pushed_problems


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--out", default="experiments/results/solver_bytes.json")
    args = ap.parse_args(argv)
    cfg, B = jd.DMPCConfig(), args.batch
    batch = random_pushed_problems(cfg, B, seed=1)
    s0 = jax.vmap(lambda p: dd.init_state(cfg, p))(batch)
    Hz = jax.vmap(lambda p: preconditioning.height_tracking_hessian(cfg, p))(batch)
    met = jax.vmap(lambda p, s, h: dd._metrics_at(cfg, p, s, h))(batch, s0, Hz)

    def J_b(p, s, U, T):
        return dd.J_balance(cfg, p, U, T, s.phi, s.theta, s.Phi, s.V, s.rho)

    def J_s(p, s, F, V):
        return dd.J_slippage(cfg, p, F, V, s.phi, s.theta, s.U, s.Theta, s.rho)

    def grad(f, a, b):
        return jax.value_and_grad(f, argnums=(0, 1), has_aux=True)(a, b)

    parts = {
        "iterate": (lambda p, m, s: dd._iterate(cfg, p, m, s), (batch, met, s0)),
        "J_b value and gradient": (lambda p, s: grad(lambda U, T: J_b(p, s, U, T), s.U, s.Theta),
                                   (batch, s0)),
        "J_b value (one trial)": (lambda p, s: J_b(p, s, s.U, s.Theta), (batch, s0)),
        "J_s value and gradient": (lambda p, s: grad(lambda F, V: J_s(p, s, F, V), s.Phi, s.V),
                                   (batch, s0)),
        "J_s value (one trial)": (lambda p, s: J_s(p, s, s.Phi, s.V), (batch, s0)),
        "balance direction": (lambda m, s, p: preconditioning.balance_direction(
            m, s.U, s.Theta, cfg.dt, p.weights.omega_b), (met, s0, batch)),
        "slippage direction": (lambda m, s: preconditioning.slippage_direction(m, s.Phi, s.V),
                               (met, s0)),
        "metrics refresh": (lambda p, s, h: dd._metrics_at(cfg, p, s, h), (batch, s0, Hz)),
    }  # fmt: skip
    rows = []
    print(f"# {jax.devices()[0].device_kind}, batch {B}, per instance")
    print("| part | MFLOP | KB |\n|---|---|---|")
    for name, (fn, a) in parts.items():
        c = roofline.xla_cost(jax.jit(jax.vmap(fn)).lower(*a).compile())
        rows.append({"part": name, "flops": c["flops"] / B, "bytes": c["bytes"] / B})
        print(f"| {name} | {c['flops'] / B / 1e6:.3f} | {c['bytes'] / B / 1e3:.1f} |")
    # one instance's bytes of each field (summed over each field's leaves)
    metric_bytes = {k: sum(int(x[0].nbytes) for x in jax.tree.leaves(v))
                    for k, v in met._asdict().items()}  # fmt: skip
    print(f"metrics held per instance: {sum(metric_bytes.values()) / 1e3:.1f} KB {metric_bytes}")
    with open(args.out, "w") as f:
        json.dump({"device": jax.devices()[0].device_kind, "batch": B, "rows": rows,
                   "metric_bytes": metric_bytes}, f, indent=2)  # fmt: skip


if __name__ == "__main__":
    main()
