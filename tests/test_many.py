"""Batched solves in passes (jaxdmpc.many): the result of one vmapped solve, bitwise."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdmpc as jd
from jaxdmpc import dual_decomposition as dd
from jaxdmpc.batching import chunked_vmap, default_chunk
from jaxdmpc.benchmarks.states import random_pushed_problems
from jaxdmpc.errors import ConfigError
from jaxdmpc.many import pass_bounds, solve_many

# The batch: ten states that converge within the first pass (9 iterations, the default passes'
# first) and N_SLOW that need more, found among 2048 random pushed states (seed 2048) by
# solving them all once (a fixed list of indices went stale whenever the solver's iteration
# counts moved; with the ray line search no state of the 2048 needs more than 12).
FIRST_PASS, N_SLOW = 9, 14


@pytest.fixture(scope="module")
def batch():
    cfg = jd.DMPCConfig()
    every = random_pushed_problems(cfg, 2048, seed=2048)
    solve_all = jax.jit(chunked_vmap(lambda p: jd.solve(cfg, p).iterations, default_chunk()))
    it = np.asarray(solve_all(every))
    fast = np.flatnonzero(it <= FIRST_PASS)[:10]
    slow = np.flatnonzero(it > FIRST_PASS)[:N_SLOW]
    assert fast.size == 10 and slow.size >= 10, "too few stragglers among the 2048 states"
    return cfg, jax.tree.map(lambda x: x[jnp.asarray(np.r_[fast, slow])], every)


# the metric schedules: period 3; a first block of 3 then 6 (dmpc.metric_first_blocks),
# whose later passes run blocks of 6 from a block end, as the uninterrupted solve does; first
# blocks of 3 and 6, then 3 (a pass may end inside the first blocks: 3, then 9 runs the 6)
SCHEDULES = {
    "period 3": (((), 3), ((9,), (6, 9, 24))),
    "3 then 6": (((3,), 6), ((9,), (3, 9, 21))),
    "3, 6 then 3": (((3, 6), 3), ((9,), (3, 9, 12, 24))),
}


@pytest.mark.parametrize("schedule", list(SCHEDULES))
def test_passes_give_the_uninterrupted_solve(batch, schedule):
    cfg, b = batch
    (first, period), pass_sets = SCHEDULES[schedule]
    cfg = dataclasses.replace(cfg, metric_first_blocks=first, metric_period=period)
    ref = jax.jit(chunked_vmap(lambda p: jd.solve(cfg, p), default_chunk()))(b)
    slow = np.asarray(ref.iterations) > FIRST_PASS
    assert slow.sum() >= 10, "the states lost their stragglers"
    for passes in pass_sets:
        got = solve_many(cfg, b, passes=passes)
        # Instances that finish in the first 9 iterations ran the same program on the same
        # batch (on the CPU every pass is chunks of 16, one vmap width; on a GPU a later
        # pass's batch is another width): bitwise equal, log and flags included.
        fast = ~slow
        for f in ("U", "V", "W", "cost", "iterations"):
            np.testing.assert_array_equal(
                np.asarray(getattr(got, f))[fast], np.asarray(getattr(ref, f))[fast], f
            )
        np.testing.assert_array_equal(got.log.res_u[fast], ref.log.res_u[fast])
        np.testing.assert_array_equal(got.flags.converged[fast], ref.flags.converged[fast])
        # The stragglers continue in a smaller batch, which XLA vectorises differently; their
        # optimum is flat, so float32 rounding moves the iterates: the plain vmapped solve of
        # the same 14 states in a batch of their own differs from ``ref`` by up to 8e-5 of
        # the trajectories' scale and 3e-7 in cost (measured). Tolerances: 2e-4 of the scale,
        # 2e-6 relative in cost (float32, ~16 ulps).
        for f in ("U", "V", "W"):
            a, r = np.asarray(getattr(got, f)), np.asarray(getattr(ref, f))
            np.testing.assert_allclose(a, r, rtol=0, atol=2e-4 * np.abs(r).max(), err_msg=f)
        np.testing.assert_allclose(got.cost, ref.cost, rtol=2e-6)
        assert np.all(np.asarray(got.iterations)[slow] > FIRST_PASS)
        # Every instance's first pass is the uninterrupted solve's first 9 iterations (same
        # program, same batch), and the passes are stitched where they ran: the log moves at
        # each executed iteration and repeats its last entry after the instance stopped, as
        # one solve's does (an offset in the merge, of the log or of the iteration count,
        # breaks one or the other).
        np.testing.assert_array_equal(
            got.log.res_u[:, :FIRST_PASS], ref.log.res_u[:, :FIRST_PASS], "first pass's log"
        )
        for sol in (ref, got):
            log, n = np.asarray(sol.log.res_u), np.asarray(sol.iterations)
            for i in range(n.size):
                assert np.all(log[i, n[i] - 1 :] == log[i, n[i] - 1]), (passes, i, n[i])
                assert log[i, n[i] - 2] != log[i, n[i] - 1], (passes, i, n[i])
        # one straggler either way: rounding can carry one that ran out of iterations in
        # ``ref`` (at 50) to convergence in the continued batch, or the other way round
        # (measured with the sequential line search and a first pass of 12: 24 against 23)
        assert int(np.sum(got.flags.converged)) >= int(np.sum(ref.flags.converged)) - 1


def test_default_passes_fit_the_config():
    from jaxdmpc.many import default_passes

    assert default_passes(jd.DMPCConfig()) == (9, 12, 15)
    assert default_passes(jd.DMPCConfig(metric_first_blocks=())) == (9, 12, 15)
    assert default_passes(jd.DMPCConfig(metric_period=5, metric_first_blocks=())) == (15, 20, 25)
    assert default_passes(jd.DMPCConfig(metric_period=5)) == (9, 14, 19)  # 3, 6 then 5
    assert default_passes(jd.DMPCConfig(max_iter=13)) == (9, 12)
    assert default_passes(jd.DMPCConfig(max_iter=9)) == ()
    # a first block of 3, then 6: the block ends from 9 (3, 9, 15, 21, ...)
    three_six = jd.DMPCConfig(metric_first_blocks=(3,), metric_period=6)
    assert default_passes(three_six) == (9, 15, 21)
    assert default_passes(dataclasses.replace(three_six, max_iter=16)) == (9, 15)
    # 3 and 6, then 3: the block ends 3, 9, 12, 15, ...
    assert default_passes(jd.DMPCConfig(metric_first_blocks=(3, 6))) == (9, 12, 15)
    # a first block of the period's length: the period's block ends
    assert default_passes(jd.DMPCConfig(metric_first_blocks=[3])) == (9, 12, 15)
    # passes that start inside the first blocks step through their ends (1, 3, 8, 11, ...)
    odd = jd.DMPCConfig(metric_first_blocks=(1, 2, 5))
    assert default_passes(odd) == (3, 8, 11)
    for first in ((1, 2, 5), (2, 4, 5), (1, 1, 1, 5), (3,), (3, 6), (2, 4), (1, 5)):
        for period in (2, 3, 6):
            c = jd.DMPCConfig(metric_first_blocks=first, metric_period=period)
            assert pass_bounds(c, default_passes(c))[-1] == c.max_iter  # every end a block end


def test_passes_of_a_first_block_schedule_end_at_its_block_ends():
    cfg = jd.DMPCConfig(metric_first_blocks=(3,), metric_period=6)
    assert pass_bounds(cfg, (3, 9, 21)) == [3, 9, 21, 50]
    with pytest.raises(ConfigError, match="passes") as info:
        pass_bounds(cfg, (12,))
    assert "invalid: 3 + a multiple of dmpc.metric_period = 6 (dmpc.metric_first_blocks = [3])" in (
        str(info.value)
    )
    cfg = jd.DMPCConfig(metric_first_blocks=(3, 6))  # block ends 3, 9, 12, 15, ...
    assert pass_bounds(cfg, (3, 9, 12, 27)) == [3, 9, 12, 27, 50]
    for bad in (6, 10):
        with pytest.raises(ConfigError, match="passes") as info:
            pass_bounds(cfg, (bad,))
        assert "3, or 9 + a multiple of dmpc.metric_period = 3" in str(info.value)
    # the blocks after a pass's end: those first blocks not yet run, then the period
    assert cfg.metric_schedule_after(3).metric_first_blocks == (6,)
    assert cfg.metric_schedule_after(9).metric_first_blocks == ()
    assert cfg.metric_schedule_after(0) == cfg


@pytest.mark.parametrize(
    ("passes", "what"),
    [((50,), "dmpc.max_iter"), ((0,), "dmpc.max_iter"), ((10,), "metric_period"),
     ((12, 6), "increasing"), ((1.5,), "integers")],
)  # fmt: skip
def test_bad_passes_name_the_field(passes, what):
    with pytest.raises(ConfigError, match="passes") as info:
        pass_bounds(jd.DMPCConfig(metric_first_blocks=()), passes)  # period 3 from 0
    assert what in str(info.value)


def test_executed_iterations_count_what_each_pass_runs():
    from jaxdmpc.benchmarks.solver import executed_iterations, executed_work

    cfg = jd.DMPCConfig(metric_first_blocks=())  # metric_period 3 from 0, max_iter 50
    it = np.array([8, 9, 13, 30] * 64)  # 256 instances, half still running after 12
    # one pass: every instance runs the slowest's 30 iterations
    assert executed_iterations(cfg, it, ()) == 30
    # passes at 12: 256 x 12, then the 128 stragglers (bucket 128) x 18 more
    assert executed_iterations(cfg, it, (12,)) == (256 * 12 + 128 * 18) / 256
    # a pass of 38 iterations (12 to 50) runs 13 whole blocks, 39 body evaluations
    assert executed_iterations(cfg, np.array([8] * 8 + [50] * 8), (12,)) == (16 * 12 + 8 * 39) / 16
    # in chunks of 16 (the CPU) each chunk of [8, 9, 13, 30] x 4 is its own vmap: the same
    it2 = np.array([8] * 16 + [30] * 16)  # here the first chunk stops at 9 (3 blocks)
    assert executed_iterations(cfg, it2, (), chunk=16) == (16 * 9 + 16 * 30) / 32

    # a first block of 3, then 6: the first pass to 9 is 2 blocks; the stragglers' pass
    # (9 to 50, blocks of 6 from 9) runs their slowest's 21 more as 24, in 4 blocks
    first = jd.DMPCConfig(metric_first_blocks=(3,), metric_period=6)
    assert executed_work(first, it, (9,)) == ((256 * 9 + 128 * 24) / 256, (256 * 2 + 128 * 4) / 256)
    # one pass: 30 iterations occupy 3 + 5 x 6 = 33 (6 blocks); 8 occupy 9 (2 blocks)
    assert executed_work(first, it, ()) == (33, 6)
    assert executed_work(first, np.array([8] * 4), ()) == (9, 2)
    assert executed_work(cfg, it, ()) == (30, 10)
    # first blocks of 3 and 6, then 3, passes at 3 and 9: the whole batch runs 3 (a block),
    # then the 6 (a block), then the 128 past 9 run their slowest's 21 as 7 blocks of 3
    lead = jd.DMPCConfig(metric_first_blocks=(3, 6))
    assert executed_work(lead, it, (3, 9)) == (3 + 6 + 21 / 2, 1 + 1 + 7 / 2)


def test_buckets_pad_less_than_a_quarter_and_few_shapes_compile():
    from jaxdmpc.many import MIN_BUCKET, bucket_size, pad_to_bucket

    sizes = np.array([bucket_size(n) for n in range(1, 70000)])
    n = np.arange(1, 70000)
    assert np.all(sizes >= np.maximum(n, MIN_BUCKET))
    assert np.all((sizes - n)[n > MIN_BUCKET] < n[n > MIN_BUCKET] / 4)
    # at most four shapes between two powers of two (here 2^k, k = 3..16, then 2^16 .. 70000)
    assert np.unique(sizes).size <= 4 * 14 + 1
    assert [bucket_size(k) for k in (8, 9, 128, 129, 173000)] == [8, 10, 128, 160, 196608]
    x = np.array([5, 2, 9])
    assert pad_to_bucket(x).tolist() == [5, 2, 9] + [5] * (MIN_BUCKET - 3)
    # one bucket an octave: the next power of two
    assert [bucket_size(k, 1) for k in (9, 128, 129, 173000)] == [16, 128, 256, 262144]


@pytest.mark.parametrize("bad", [0, 3, 128, 2.0, "4", True])
def test_solve_many_refuses_a_bucket_count_that_is_not_a_small_power_of_two(bad):
    from jaxdmpc.many import solve_many

    with pytest.raises(ConfigError, match="per_octave") as info:
        solve_many(jd.DMPCConfig(), None, per_octave=bad)
    assert "one of [1, 2, 4" in str(info.value)


def test_bench_refuses_passes_that_do_not_fit_a_metric_period_before_compiling():
    from jaxdmpc.benchmarks.solver import throughput

    with pytest.raises(ConfigError, match="metric_period = 6") as info:
        throughput(jd.DMPCConfig(), [4], ["dense"], 1, {}, pass_sets=[(9,)], metric_periods=[3, 6])
    assert "passes = 9" in str(info.value)


def test_metric_schedule_specs_parse_label_and_configure():
    from jaxdmpc.benchmarks.solver import _period_label, _with_period, parse_metric_period

    assert parse_metric_period("3") == 3
    assert parse_metric_period("3,6") == ((3,), 6)
    assert parse_metric_period("3,6,3") == ((3, 6), 3)
    for bad in ("3,0", "x", "3,,6", "-3", ",".join(["1"] * 10)):
        with pytest.raises(ConfigError, match="--metric-periods"):
            parse_metric_period(bad)
    cfg = _with_period(jd.DMPCConfig(), parse_metric_period("3,6,3"))
    assert (cfg.metric_first_blocks, cfg.metric_period) == ((3, 6), 3)
    assert _period_label({"metric_period": 3, "metric_first_blocks": [3, 6]}) == "3,6,3"
    assert _period_label({"metric_period": 3, "metric_first_blocks": []}) == "3"
    # rows written before metric_first_blocks (2026-12-24) name the first block's length
    assert _period_label({"metric_period": 6, "metric_first_period": 3}) == "3,6"
    assert _period_label({"metric_period": 3, "metric_first_period": 3}) == "3"


def test_xla_counts_are_per_instance_of_one_chunk_and_the_estimate_adds_the_loops():
    """XLA counts a loop's body once: ``lax.map`` over chunks too, so a chunked_vmap program's
    count is one chunk's (batching.counted_width), and the DMPC solve's count does not grow
    with its iteration limit. The benchmark's per-solve figures divide by the chunk's width
    (before 2026-12-21 by the batch: a batch of 32 in chunks of 16 read half the count of a
    batch of 8), and its estimate adds the executed blocks' metric refreshes and iterations
    to the solve's count (before: the count times the mean iterations, set-up included)."""
    from jaxdmpc.batching import counted_width
    from jaxdmpc.benchmarks import roofline
    from jaxdmpc.benchmarks.solver import estimate_per_solve, piece_costs, throughput

    def f(x):
        return jnp.sum(jnp.tanh(x @ x.T))

    def flops(fn, n):
        return roofline.xla_cost(jax.jit(fn).lower(jnp.ones((n, 8, 8))).compile())["flops"]

    one = flops(jax.vmap(f), 4) / 4
    for chunk, n in ((1, 6), (4, 4), (4, 12), (None, 12)):
        per = flops(chunked_vmap(f, chunk), n) / counted_width(n, chunk)
        # (rel 1e-2: lax.map's own counter and index arithmetic add a few FLOPs, 2 of 1087)
        assert per == pytest.approx(one, rel=1e-2), (chunk, n)

    cfg = jd.DMPCConfig(metric_first_blocks=())  # period 3 from 0 (checked below)
    p = random_pushed_problems(cfg, 1, seed=0)
    counts = []
    for max_iter in (30, 60):
        c = dataclasses.replace(cfg, max_iter=max_iter)
        solve = jax.vmap(lambda q, c=c: dd.solve(c, q).U)
        counts.append(roofline.xla_cost(jax.jit(solve).lower(p).compile())["flops"])
    assert counts[0] == pytest.approx(counts[1], rel=0.02)  # the loop's body once
    refresh, iteration = piece_costs(cfg, p)
    assert refresh["flops"] > 0 and iteration["flops"] > 0
    assert counts[0] > refresh["flops"] + iteration["flops"]  # set-up and end besides
    est = estimate_per_solve(100.0, 10.0, 1.0, executed=12, blocks=4)
    assert est == 100.0 + 3 * 10.0 + 11 * 1.0
    assert estimate_per_solve(100.0, 10.0, 1.0, executed=0, blocks=0) == 100.0

    ceil = {"f32_flops_per_s": 1e12, "bandwidth_bytes_per_s": 1e11}  # any: not read here
    rows = throughput(cfg, [8, 32], ["cumsum"], 1, ceil)
    small, large = rows
    for key in ("xla_flops_per_solve_loop_body_once", "xla_bytes_per_solve_loop_body_once"):
        assert large[key] == pytest.approx(small[key], rel=0.05), key
    for r in rows:
        # period 3, no first block of its own: every executed block is 3 iterations
        assert r["executed_blocks_per_solve"] == pytest.approx(
            r["executed_iterations_per_solve"] / 3
        )
        want = estimate_per_solve(
            r["xla_flops_per_solve_loop_body_once"], r["xla_flops_per_metric_refresh"],
            r["xla_flops_per_iteration"], r["executed_iterations_per_solve"],
            r["executed_blocks_per_solve"],
        )  # fmt: skip
        assert r["est_flops_per_solve"] == pytest.approx(want)
        assert r["est_flops_per_solve"] > r["xla_flops_per_solve_loop_body_once"]

    # the not-converged count is that of the solves' own flags (max_iter 6: most need more)
    short = dataclasses.replace(cfg, max_iter=6, preview_method="dense", line_search="ray")
    (row,) = throughput(short, [8], ["dense"], 1, ceil)
    conv = jax.jit(chunked_vmap(lambda q: dd.solve(short, q).flags.converged, default_chunk()))
    want = int(np.sum(~np.asarray(conv(random_pushed_problems(short, 8, seed=8)))))
    assert row["not_converged"] == want > 0
