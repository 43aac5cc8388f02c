"""Large batches of DMPC solves in passes, so that a few slow instances do not set the cost of
all the others.

A vmapped :func:`jaxdmpc.dual_decomposition.solve` runs its ``while_loop`` until every
instance of the batch has converged: the batch pays the iterations of its slowest instance.
Measured on an H100 (``jaxdmpc bench solver``, 131072 random pushed states, 2026-12-15): mean
9.2 iterations, max 50, so every instance ran 50. :func:`solve_many` runs the whole batch up
to the first bound of ``passes`` (the end of a metric block), then only the instances
that have not converged, gathered into a smaller batch (padded to :func:`bucket_size`, so a
few shapes compile), from their state, up to the next bound, and so on to ``max_iter``.

Because a pass ends at a block boundary, where :func:`solve` rebuilds its metrics from the
state anyway, the continued iterates are those of one uninterrupted solve: same iterations,
same solution (tested against ``vmap(solve)``). An instance whose state is non-finite at a
boundary is not continued (its result is the first guess, as from one solve); the fallback
of a continuation that turns non-finite later is its state at the boundary. The log of an
instance that converged in an early pass repeats its last entry to ``max_iter``, as
:func:`solve` does.

Host-side (the stragglers are found between passes): call it from Python, not inside
``jit``. On the CPU each pass runs in chunks (:mod:`jaxdmpc.batching`).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import dual_decomposition as dd
from .batching import chunked_vmap, default_chunk
from .errors import ConfigError
from .problem import DMPCConfig, PreviewProblem, block_end

# Passes end after 3, 4 and 5 metric blocks (9, 12, 15 iterations by default). Of 16384 random
# pushed states 67 % converge within 9 iterations, 99.2 % within 12: the batch then runs 10.7
# iterations per instance, against 12.6 for one boundary at 12 (executed_iterations of
# jaxdmpc.benchmarks.solver on the counts, no chunks; CPU, 2026-12-17, BENCHMARKS.md)
DEFAULT_BLOCKS = (3, 4, 5)
MIN_BUCKET = 8  # smallest padded batch of a later pass


def is_block_end(cfg: DMPCConfig, k: int) -> bool:
    """Whether an uninterrupted solve rebuilds its metrics after ``k`` iterations (k > 0):
    k one of the ends of ``metric_first_blocks``, or their sum plus a multiple of the
    period."""
    return int(block_end(cfg, k)) == k


def default_passes(cfg: DMPCConfig) -> tuple[int, ...]:
    """Pass boundaries after each of ``DEFAULT_BLOCKS`` metric blocks, those below
    ``max_iter``; with first blocks of their own (``metric_first_blocks``), the block end at
    or after ``DEFAULT_BLOCKS[0]`` times the first block's length, then the schedule's next
    block end for each next entry (3 then 6: 9, 15, 21; 3, 6 then 3: 9, 12, 15; first blocks
    1, 2, 5 then 3: 3, 8, 11). Without them, that start is ``DEFAULT_BLOCKS[0]`` periods and
    the ends are b periods."""
    first = (cfg.metric_first_blocks or (cfg.metric_period,))[0]
    ends = [int(block_end(cfg, DEFAULT_BLOCKS[0] * first))]
    for _ in DEFAULT_BLOCKS[1:]:  # the schedule's next block ends (inside the first blocks too)
        ends.append(int(block_end(cfg, ends[-1] + 1)))
    return tuple(e for e in ends if e < cfg.max_iter)


def schedule_text(cfg: DMPCConfig) -> str:
    """The block ends a pass may stop at, in words (for errors)."""
    p = cfg.metric_period
    if not cfg.metric_first_blocks:
        return f"multiples of dmpc.metric_period = {p}"
    ends = cfg.metric_blocks_start[1:]
    inside = "".join(f"{e}, " for e in ends[:-1]) + ("or " if len(ends) > 1 else "")
    return (
        f"{inside}{ends[-1]} + a multiple of dmpc.metric_period = {p} "
        f"(dmpc.metric_first_blocks = {list(cfg.metric_first_blocks)})"
    )


def pass_bounds(cfg: DMPCConfig, passes) -> list[int]:
    """The iteration at which each pass ends, the last ``max_iter``; checked."""
    bounds = []
    for b in passes:
        if not (isinstance(b, int | np.integer) and 0 < b < cfg.max_iter):
            raise ConfigError("passes", b, f"integers in (0, dmpc.max_iter = {cfg.max_iter})")
        if not is_block_end(cfg, int(b)):
            raise ConfigError(
                "passes", b, f"{schedule_text(cfg)} (a pass must end where the metrics are rebuilt)"
            )  # fmt: skip
        bounds.append(int(b))
    if bounds != sorted(set(bounds)):
        raise ConfigError("passes", tuple(passes), "strictly increasing iteration counts")
    return bounds + [cfg.max_iter]


@functools.cache
def _pass_fn(cfg: DMPCConfig, chunk, warm: bool):
    if warm:
        return jax.jit(chunked_vmap(lambda ps: dd.solve(cfg, ps[0], ps[1]), chunk))
    return jax.jit(chunked_vmap(lambda p: dd.solve(cfg, p), chunk))


@jax.jit
def _to_continue(sol: dd.DMPCSolution) -> jnp.ndarray:
    """(B,) bool on the device: not converged, with a finite state."""
    finite = [jnp.all(jnp.isfinite(x).reshape(x.shape[0], -1), axis=1)
              for x in jax.tree.leaves(sol.state)]  # fmt: skip
    return ~sol.flags.converged & jnp.all(jnp.stack(finite), axis=0)


def continued(sol: dd.DMPCSolution) -> np.ndarray:
    """Indices of the instances the next pass continues: not converged, with a finite state.
    An instance whose state went non-finite is not continued: its result stays the pass's,
    whose fallback is the first guess (as one uninterrupted solve returns).

    The test runs on the device; only its (B,) mask comes to the host. Run on the host it
    copied the whole state there (724 bytes an instance: 380 MB at batch 524288) and tested
    it with NumPy, 0.23 s a pass on the 2-core CPU VM for the test alone (2026-12-24)."""
    return np.flatnonzero(np.asarray(_to_continue(sol)))


# The steps between passes are jitted: run op by op they were one dispatch and one copy of a
# batch-sized array per leaf and per step (measured on the CPU at batch 64: 93-99 ms of a
# 0.18-0.21 s solve in passes, 2.8 ms jitted; experiments/solver_pass_split.py).
@jax.jit
def _take(tree, idx):
    return jax.tree.map(lambda x: x[idx], tree)


@functools.partial(jax.jit, static_argnums=1)
def _extend(log, n: int):
    """Each log field (B, k) extended to (B, k + n) by repeating its last entry."""
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[:, -1:], n, 1)], 1), log)


@functools.partial(jax.jit, static_argnums=(3, 4))
def _merge(sol, sub, idx, done_at: int, rest: int):
    """``sol`` with the instances ``idx`` replaced by their continuation ``sub``."""
    log = jax.tree.map(
        lambda full, part: full.at[idx, done_at:].set(part), sol.log, _extend(sub.log, rest)
    )
    flags = sub.flags._replace(
        line_search_failed=sub.flags.line_search_failed | sol.flags.line_search_failed[idx]
    )
    part = sub._replace(iterations=sub.iterations + done_at, log=None, flags=flags)
    out = jax.tree.map(lambda full, p: full.at[idx].set(p), sol._replace(log=None), part)
    return out._replace(log=log)


BUCKETS_PER_OCTAVE = 4  # later passes' batch sizes between two powers of two (bucket_size)


def bucket_size(n: int, per_octave: int = BUCKETS_PER_OCTAVE) -> int:
    """A later pass's batch for ``n`` members: ``n`` rounded up to a multiple of
    ``1/per_octave`` of the largest power of two not above it (at least ``MIN_BUCKET``). At
    most ``per_octave`` shapes compile between two powers of two, and the padding stays under
    ``1/per_octave`` of the members; ``per_octave=1`` pads to the next power of two (up to
    twice the members: at batch 524288 the H100 solve's second pass ran its 160 to 173
    thousand unconverged instances as 262144; with 4, as 163840 to 196608)."""
    if n <= MIN_BUCKET:
        return MIN_BUCKET
    step = max(1, (1 << (n.bit_length() - 1)) // per_octave)
    return -(-n // step) * step


def check_per_octave(per_octave) -> int:
    """``per_octave`` if it is a power of two from 1 to 64, else a ConfigError."""
    allowed = [1 << k for k in range(7)]
    if (isinstance(per_octave, bool) or not isinstance(per_octave, int | np.integer)
            or int(per_octave) not in allowed):  # fmt: skip
        raise ConfigError("per_octave", per_octave, f"one of {allowed}")
    return int(per_octave)


def pad_to_bucket(x: np.ndarray, per_octave: int = BUCKETS_PER_OCTAVE) -> np.ndarray:
    """``x`` (a later pass's members) padded with its first element to
    :func:`bucket_size`."""
    size = bucket_size(x.size, per_octave)
    return np.concatenate([x, np.full(size - x.size, x[0], x.dtype)])


def solve_many(
    cfg: DMPCConfig,
    problems: PreviewProblem,
    passes=None,
    chunk="auto",
    per_octave: int = BUCKETS_PER_OCTAVE,
) -> dd.DMPCSolution:
    """Solve a batch of problems (leading axis) in passes; the result of ``vmap(solve)``.

    Args:
      cfg: static :class:`DMPCConfig` (its ``max_iter`` ends the last pass).
      problems: a batched :class:`PreviewProblem`.
      passes: iterations at which a pass ends and the unconverged instances are gathered,
        block ends (:func:`is_block_end`) below ``cfg.max_iter``; ``()`` is one pass; None:
        :func:`default_passes`.
      chunk: vmap chunk (:func:`jaxdmpc.batching.chunked_vmap`); "auto": chunks of 16 on
        the CPU, one vmap elsewhere.
      per_octave: a later pass's batch sizes between two powers of two
        (:func:`bucket_size`, a power of two from 1 to 64): more pad less and compile more
        shapes across calls whose unconverged counts differ.

    Returns:
      A batched :class:`jaxdmpc.dual_decomposition.DMPCSolution`; ``iterations`` counts all
      passes, ``log`` spans ``max_iter``.
    """
    bounds = pass_bounds(cfg, default_passes(cfg) if passes is None else passes)
    per_octave = check_per_octave(per_octave)
    if chunk == "auto":
        chunk = default_chunk()
    first = dataclasses.replace(cfg, max_iter=bounds[0])
    sol = _pass_fn(first, chunk, False)(problems)
    # the log over max_iter: an instance that stopped repeats its last entry (as solve does)
    sol = sol._replace(log=_extend(sol.log, cfg.max_iter - bounds[0]))
    done_at = bounds[0]
    for end in bounds[1:]:
        todo = continued(sol)
        if todo.size == 0:
            break
        idx = jnp.asarray(pad_to_bucket(todo, per_octave))
        # the blocks from done_at on, as in one solve
        step = dataclasses.replace(cfg.metric_schedule_after(done_at), max_iter=end - done_at)
        sub = _pass_fn(step, chunk, True)((_take(problems, idx), _take(sol.state, idx)))
        sol = _merge(sol, sub, idx, done_at, cfg.max_iter - end)
        done_at = end
    return sol
