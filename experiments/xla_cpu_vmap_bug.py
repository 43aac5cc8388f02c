"""XLA:CPU miscomputes a vmapped reduction -> product -> dot from 64 instances on.

Reproduces no paper figure. Found while checking :mod:`jaxdmpc.fused` (its per-instance code
vmapped by XLA) against the library's solve on the 2-core CPU VM (jaxlib 0.10.2, 2026-12-18):
the same instance gave other metrics in a batch of 256 than alone, 4 % off in a plain
product J^T K, deterministic, also on one thread. Stripped down, per instance (P = 64):

    zpos = z0 + sum(Pp * t, axis=1);  zacc = sum(Pa * t, axis=1)
    J = -(g + zacc)[:, None] * Pp + zpos[:, None] * Pa;  out = J^T Pa

``jax.jit(jax.vmap(f))`` is right to float32 rounding (3e-7 relative) up to 63 instances and
4 % off from 64 on. Likely the regression of jaxlib 0.10.2 reported as jax-ml/jax#39103
("jax.jit returns wrong results for vmapped matrix-vector product followed by reduction",
correct in 0.10.1, closed). The library's own CPU paths vmap at most ``batching.CPU_CHUNK`` (16)
instances at a time (the batched-LAPACK guard), below the threshold; ``jaxdmpc.fused`` does
too since it was found. This script prints the error per batch size and writes JSON, so a
newer jaxlib can be checked.

    python experiments/xla_cpu_vmap_bug.py [--out FILE]
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

P = 64


def maps():
    i = np.arange(P)
    lower = i[None, :] <= i[:, None]
    Pp = np.where(lower, 1e-3 * (i[:, None] - i[None, :] + 1.0) ** 2, 0.0)
    Pa = np.where(lower, 0.025, 0.0)
    return Pp, Pa


def f(t, z0, Pp, Pa):
    zpos = z0 + jnp.sum(Pp * t[None, :], axis=1)
    zacc = jnp.sum(Pa * t[None, :], axis=1)
    J = -(9.81 + zacc)[:, None] * Pp + zpos[:, None] * Pa
    return jnp.dot(J.T, Pa, precision="highest")


def worst_error(batch: int, seed: int = 0) -> float:
    """Largest relative error of jit(vmap(f)) against float64 NumPy over a batch."""
    rng = np.random.default_rng(seed)
    Pp, Pa = maps()
    t = rng.standard_normal((batch, P)) * (np.arange(P) < 40)
    z0 = 0.5 + 0.01 * rng.standard_normal(batch)
    Pp32, Pa32 = jnp.asarray(Pp, jnp.float32), jnp.asarray(Pa, jnp.float32)
    fn = jax.jit(jax.vmap(lambda a, b: f(a, b, Pp32, Pa32)))
    out = np.asarray(fn(jnp.asarray(t, jnp.float32), jnp.asarray(z0, jnp.float32)), np.float64)
    t32 = np.asarray(jnp.asarray(t, jnp.float32), np.float64)
    z32 = np.asarray(jnp.asarray(z0, jnp.float32), np.float64)
    Pp, Pa = np.asarray(Pp32, np.float64), np.asarray(Pa32, np.float64)
    err = 0.0
    for k in range(batch):
        J = -(9.81 + Pa @ t32[k])[:, None] * Pp + (z32[k] + Pp @ t32[k])[:, None] * Pa
        ref = J.T @ Pa
        err = max(err, float(np.max(np.abs(out[k] - ref)) / np.max(np.abs(ref))))
    return err


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="experiments/results/xla_cpu_vmap_bug.json")
    args = ap.parse_args(argv)
    rows = [{"batch": b, "max_rel_error": worst_error(b)} for b in (1, 16, 32, 63, 64, 128, 256)]
    print(f"# jax {jax.__version__}, {jax.devices()[0].device_kind}")
    print("| batch | max relative error (float32 rounding: ~3e-7) |\n|---|---|")
    for r in rows:
        print(f"| {r['batch']} | {r['max_rel_error']:.2e} |")
    res = {"jax": jax.__version__, "device": jax.devices()[0].device_kind, "rows": rows}
    with open(args.out, "w") as fh:
        json.dump(res, fh, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
