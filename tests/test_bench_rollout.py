"""``jaxdmpc bench rollout`` end to end on the CPU, at its smallest (one environment, one
planner period): every row it writes is a measurement of the closed loop it names.

The GPU run of 2026-12-21 stopped at its first closed-loop row: the benchmark gave the batch
one push row broadcast over the steps, which ``rollout`` refuses since 36d46c5 (a schedule of
other periods was read clamped); no test ran the benchmark itself."""

from __future__ import annotations

import json

import numpy as np

from jaxdmpc.benchmarks import rollout


def test_the_rollout_benchmark_runs_and_writes_its_rows(tmp_path):
    out = tmp_path / "bench.json"
    res = rollout.run(batch_sizes=(1,), planner="zmp_preview", duration=0.01, repeats=1,
                      out=str(out))  # fmt: skip
    (row,) = res["rows"]
    assert row["batch"] == 1 and row["steps"] == 5  # one planner period of 5 physics steps
    for key in ("closed_loop_steps_per_s", "physics_steps_per_s", "ratio_closed_over_physics"):
        assert np.isfinite(row[key]) and row[key] > 0, (key, row[key])
    assert row["ratio_closed_over_physics"] == row["physics_s"] / row["closed_loop_s"]
    assert json.loads(out.read_text())["rows"] == json.loads(json.dumps(res["rows"]))
