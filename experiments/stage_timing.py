"""Shared by the profile scripts (``profile_closed_loop.py``, ``profile_admm_setup.py``):
each stage jitted alone over a batch of identical inputs, compiled, timed (best of
``repeats`` after a warm-up), with XLA's counts per environment; the JSON rewritten after
every stage, so that a run cut short (a device call's limit) keeps what it measured."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp

from jaxdmpc.benchmarks import roofline
from jaxdmpc.sim import closed_loop as cl


def bcast(tree, batch: int):
    """Every leaf of ``tree`` repeated along a new leading axis of ``batch``."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), tree)


def time_stages(stages: dict, batch: int, repeats: int, out: str | None) -> dict:
    """``stages``: name -> (fn, args), args a tuple of one environment's inputs. Returns
    name -> {seconds, compile_seconds, flops_per_env, bytes_per_env}."""
    rows = {}
    for name, (fn, args) in stages.items():
        t, t_c, cost = roofline.compile_and_time(
            cl.rollout_batch(fn), tuple(bcast(a, batch) for a in args), repeats
        )
        rows[name] = {"seconds": t, "compile_seconds": t_c,
                      "flops_per_env": cost["flops"] / batch,
                      "bytes_per_env": cost["bytes"] / batch}  # fmt: skip
        print(f"{name}: {1e3 * t:.3f} ms (compile {t_c:.1f} s)", flush=True)
        write_json(out, {"batch": batch, "stages": rows})
    return rows


def write_json(out: str | None, result: dict) -> None:
    """``result`` to the file ``out`` (nothing where ``out`` is None)."""
    if out:
        with open(out, "w") as f:
            json.dump(result, f, indent=2)
