"""The H100's TF32 failure of the closed loop, reproduced on a CPU: float32 matrix products
with their inputs rounded to TF32 (10-bit mantissa), as an NVIDIA tensor core computes them
under JAX's default precision, against the library's true float32 (jaxdmpc.linalg.true_float32).

Reproduces no paper figure. Why it exists: the 10,000-walk sweep on an H100 (2026-12-15,
before true_float32) counted whole-body-QP steps "not converged" in most control steps and
"failed" (non-finite) in some, where the same walks on the CPU count none. A CPU computes
every float32 product in float32 whatever the precision flag says, so the failure cannot be
seen here directly; this script rounds the inputs of every product left at the default
precision to TF32 (round to nearest on the 13 low mantissa bits; the tensor core multiplies
the rounded values exactly and accumulates in float32) and runs the default walk under each
framework:

  true_float32   the library as shipped: products pinned to HIGHEST, no rounding
  tf32           jax_default_matmul_precision = "default" (what a user had before the fix,
                 and what every GPU run of this project before 2026-12-15 computed)

    python experiments/tf32_emulation.py [--planners dmpc zmp_preview] [--amplitude 1.0]

Prints a table (WBC steps not converged / failed, falls, max nu, foot slip) and writes
experiments/results/tf32_emulation.json.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax._src.lax import lax as lax_internal

from jaxdmpc.config import load_config
from jaxdmpc.mjx_comparison import metrics_of, pushed, rollout_fn, setup

_DOT = lax_internal.dot_general
_LOW = (None, "default", "DEFAULT", "tensorfloat32", "fastest")


def _tf32(x):
    """float32 rounded to TF32 (sign, 8-bit exponent, 10-bit mantissa), round to nearest."""
    b = jax.lax.bitcast_convert_type(x, jnp.uint32)
    b = (b + jnp.uint32(0x1000)) & jnp.uint32(0xFFFFE000)
    return jax.lax.bitcast_convert_type(b, jnp.float32)


def _emulated_dot(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None,
                  **kw):  # fmt: skip
    pinned = precision not in (None, jax.lax.Precision.DEFAULT)
    default = jax.default_matmul_precision.value
    f32 = jnp.result_type(lhs) == jnp.float32 and jnp.result_type(rhs) == jnp.float32
    if f32 and not pinned and default in _LOW:
        lhs, rhs = _tf32(lhs), _tf32(rhs)
    return _DOT(lhs, rhs, dimension_numbers, precision, preferred_element_type, **kw)


KEYS = ("fallen", "nu_max", "cop_rms", "com_height_range", "foot_slip_left", "foot_slip_right",
        "foot_travel_left", "foot_travel_right",
        "wbc_not_converged_steps", "wbc_failed_steps", "planner_failed_calls")  # fmt: skip


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planners", nargs="+", default=["dmpc", "zmp_preview"])
    ap.add_argument("--amplitude", type=float, default=1.0, help="factor on the default pushes")
    ap.add_argument("--out", default="experiments/results/tf32_emulation.json")
    args = ap.parse_args(argv)
    lax_internal.dot_general = _emulated_dot  # jnp.matmul, einsum, @ look it up here
    jax.lax.dot_general = _emulated_dot
    cfg = load_config()
    robot, sched0, ref = setup(cfg)
    sched, push_times = pushed(cfg, sched0, args.amplitude)
    w = cfg.weights.to_weights(jnp.float32)
    rows = []
    for mode in ("true_float32", "tf32"):
        for planner in args.planners:
            prec = None if mode == "true_float32" else "default"
            with jax.default_matmul_precision(prec):
                fn = rollout_fn(cfg, robot, planner)  # a fresh jit: traced under this mode
                t0 = time.perf_counter()
                roll = jax.tree.map(np.asarray, jax.block_until_ready(fn(w, sched)))
            wall = time.perf_counter() - t0
            m = metrics_of(cfg, roll, sched, ref, push_times)
            row = {"mode": mode, "planner": planner, "amplitude": args.amplitude,
                   "steps": int(sched.zmp.shape[0]), "wall_s": wall,
                   **{k: m[k] for k in KEYS}}  # fmt: skip
            rows.append(row)
            print(
                f"{mode:13s} {planner:12s} WBC not converged {m['wbc_not_converged_steps']:5d}"
                f" / failed {m['wbc_failed_steps']:4d} of {row['steps']} steps  fallen "
                f"{m['fallen']!s:5s} max nu {m['nu_max']:.3f}  slip "
                f"{1e3 * max(m['foot_slip_left'], m['foot_slip_right']):6.1f} mm (travel "
                f"{1e3 * max(m['foot_travel_left'], m['foot_travel_right']):6.1f} mm)",
                flush=True,
            )
            with open(args.out, "w") as f:
                json.dump({"machine": jax.devices()[0].device_kind, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
