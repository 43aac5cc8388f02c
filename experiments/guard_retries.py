"""How often the guarded inverse of the metric refresh retries, batch-wide.

Reproduces no paper figure; a question of issue 5's profile. ``preconditioning.build`` inverts
the balance metric's Schur complement S with :func:`jaxdmpc.linalg.spd_inverse_guarded`: a
``lax.while_loop`` that re-inverts with a larger Tikhonov term while the inverse is not
finite with a positive diagonal. Under ``vmap`` that loop runs for the whole batch as long
as one instance needs it: each retry costs the batch one more inverse of S (on an H100,
compiled for batch 65536, the retry body is 134.5 KB an instance against the refresh's
528.8 KB; ``experiments/aot_kernels.py``). This counts, for random pushed states, the
instances whose first inverse of S is bad: at the first guess, and at the states where the
solve's first pass stops (its next refresh)::

    python3 experiments/guard_retries.py --batch 4096              # CPU: the sweep inverse
    python3 experiments/guard_retries.py --batch 524288 --out g.json  # GPU: cuSOLVER Cholesky

A batch with any bad instance runs the retry loop at that refresh. The CPU inverts by
sweeps, a GPU by Cholesky: the counts are each platform's own.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp

from jaxdmpc import dual_decomposition as dd
from jaxdmpc import many, preconditioning
from jaxdmpc.benchmarks.states import random_pushed_problems
from jaxdmpc.linalg import inverse_is_bad, spd_inverse
from jaxdmpc.preview import preview_many
from jaxdmpc.problem import DMPCConfig


def schur_bad(cfg: DMPCConfig, p, s: dd.DMPCState):
    """True where the first inverse of the refresh's S at state ``s`` is bad (one instance):
    the S of :func:`jaxdmpc.preconditioning.balance_schur`, the test of
    :func:`jaxdmpc.linalg.inverse_is_bad`."""
    c_b, z_b = preview_many(((p.c0, s.U), (p.z0, s.Theta)), cfg.dt, cfg.preview_method)
    Hz = preconditioning.height_tracking_hessian(cfg, p)
    S = preconditioning.balance_schur(cfg, p, c_b, z_b, s.rho, Hz)[3]
    return inverse_is_bad(spd_inverse(S))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    cfg = DMPCConfig()
    problems = random_pushed_problems(cfg, a.batch, seed=a.batch)
    count = jax.jit(lambda ps, ss: jnp.sum(jax.vmap(lambda p, s: schur_bad(cfg, p, s))(ps, ss)))
    t0 = time.perf_counter()
    s0 = jax.jit(jax.vmap(lambda p: dd.init_state(cfg, p)))(problems)
    first = dataclasses.replace(cfg, max_iter=many.default_passes(cfg)[0])
    sol = many._pass_fn(first, many.default_chunk(), False)(problems)
    after = f"after the first pass ({first.max_iter} iterations)"
    rows = {"first guess": int(count(problems, s0)), after: int(count(problems, sol.state))}
    dev = jax.devices()[0]
    out = {"device": getattr(dev, "device_kind", str(dev)), "jax": jax.__version__,
           "batch": a.batch, "scheme": cfg.scheme, "bad_first_inverse_of_S": rows,
           "seconds": time.perf_counter() - t0, "date": time.strftime("%Y-%m-%d")}  # fmt: skip
    print(json.dumps(out, indent=1))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
