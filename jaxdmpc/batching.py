"""Batched solves that never hang on the CPU.

``jax.jit(jax.vmap(...))`` of code with batched LAPACK calls (Cholesky, triangular solves)
deadlocks on the 2-core CPU machines with jaxlib 0.10.2 once the batch is large (measured: a
vmap of 256 DMPC solves hung in 1 of 1 runs; 64 MJX steps in 5 of 6; the project's
design notes of 2026-12).
Chunks of CPU_CHUNK instances, each chunk ``vmap``-ed and the chunks run by ``lax.map``,
complete. On accelerators the whole batch is one ``vmap``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ConfigError

CPU_CHUNK = 16  # largest vmap width seen to complete every time on the 2-core CPU
# The MJX closed loop factorises with LAPACK (mass matrix, MuJoCo's Newton solver, the
# whole-body QP's KKT systems): on the CPU it is never vmapped, environments run one by one.
MJX_CPU_CHUNK = 1


def default_chunk(backend: str | None = None, cpu_chunk: int = CPU_CHUNK) -> int | None:
    """``cpu_chunk`` on the CPU backend, None (one vmap) elsewhere."""
    return cpu_chunk if (backend or jax.default_backend()) == "cpu" else None


def counted_width(n: int, chunk: int | None) -> int:
    """The instances that XLA's cost analysis counts in :func:`chunked_vmap` ``(fun, chunk)``
    of a batch of ``n``: ``lax.map`` is a loop, whose body (one chunk) is counted once, so a
    per-instance figure divides by this, not by ``n``."""
    return n if chunk is None else min(n, chunk)


def chunked_vmap(fun, chunk: int | None):
    """``vmap(fun)`` over the leading axis, run as ``lax.map`` over chunks of ``chunk``.

    The batch is padded to a multiple of ``chunk`` by repeating its last element and the
    padding is dropped from the result. ``chunk=None`` is a plain ``vmap``; ``chunk=1`` is
    ``lax.map`` of ``fun`` itself (no batching rule is applied).
    """
    if chunk is not None and not (
        isinstance(chunk, int | np.integer) and not isinstance(chunk, bool) and chunk >= 1
    ):
        raise ConfigError("chunk", chunk, "None (one vmap) or an integer >= 1")
    vfun = jax.vmap(fun)
    if chunk is None:
        return vfun
    if chunk == 1:  # no batched op at all: one instance after the other
        return functools.wraps(fun)(lambda batch: jax.lax.map(fun, batch))

    @functools.wraps(fun)
    def run(batch):
        n = jax.tree.leaves(batch)[0].shape[0]
        if n <= chunk:
            return vfun(batch)
        n_chunks = -(-n // chunk)
        pad = n_chunks * chunk - n

        def split(x):
            if pad:
                x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)], axis=0)
            return x.reshape((n_chunks, chunk) + x.shape[1:])

        out = jax.lax.map(vfun, jax.tree.map(split, batch))
        return jax.tree.map(lambda y: y.reshape((n_chunks * chunk,) + y.shape[2:])[:n], out)

    return run
