"""The console script: the main job end to end on a short scenario, errors, help."""

import json
import pathlib
import subprocess
import sys

import pytest

from jaxdmpc import config
from jaxdmpc.cli import PLANNERS, main

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_run_mjx_writes_summary_report_and_figures(tmp_path, capsys):
    """The main job on the MJX iCub, shortened to 0.6 s of standing with a push."""
    out = tmp_path / "mjx"
    rc = main(
        [
            "run", "--out", str(out), "--no-progress",
            "--set", "walk.n_steps=0",
            "--set", "scenario.duration=0.6",
            "--set", 'run.planners=["dmpc", "zmp_preview"]',
            "--set", "scenario.pushes=[{t=0.2, duration=0.1, force=[0.0, 20.0, 0.0]}]",
        ]
    )  # fmt: skip
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["plant_kind"] == "mjx" and set(s["metrics"]) == {"dmpc", "zmp_preview"}
    for m in s["metrics"].values():
        assert m["finite"] and not m["fallen"] and m["cop_rms"] > 0 and m["nu_max"] > 0
        # the push is seen, in the friction the soles need within its critical window.
        # Measured, this 20 N push / the same run pushed with 1e-6 N: nu_max_critical dmpc
        # 0.0210 / 0.0030, zmp_preview 0.0550 / 0.0064. (The CoP error is no sign of it
        # here: standing unpushed it already reaches 27 mm in the window, 31 mm pushed.)
        # An unpushed run to compare against would add minutes of MJX, so the bar is fixed.
        assert m["nu_max_critical"] > 0.012, m
    for f in ["report.md", "cop_x.png", "nu.png", "com_height.png", "convergence.png"]:
        assert (out / f).stat().st_size > 0, f
    report = (out / "report.md").read_text()
    assert "0.34" in report and "MJX" in report
    rendered = (out / "render_dmpc" / "snapshots.png").exists()
    assert rendered or "no offscreen OpenGL" in capsys.readouterr().out


def test_run_reduced_writes_summary_report_and_figures(tmp_path):
    out = tmp_path / "out"
    args = [
        "run",
        "--no-progress",
        "--set",
        "run.plant=reduced",
        "--set",
        "walk.n_steps=2",
        "--set",
        "scenario.pushes=[{t=1.2, duration=0.1, force=[0.0, 60.0, 0.0]}]",
        "--set",
        f"run.planners={json.dumps(list(PLANNERS))}",
    ]
    assert main([*args, "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert set(s["metrics"]) == set(PLANNERS) == set(config.PLANNERS)
    for m in s["metrics"].values():
        assert m["finite"] and m["cop_rms"] > 0 and m["nu_max"] > 0
        assert m["contact_lost_steps"] == 0
    assert "| contact_lost_steps |" in (out / "report.md").read_text()
    # the push is seen: against the same walk unpushed (a few seconds, the planners being
    # compiled by now) every planner's largest CoP error grows more than 5 times. Measured,
    # pushed / unpushed: dmpc 105.6 / 7.2 mm, zmp_preview 117.8 / 4.9, linear_mpc 106.2 / 7.6
    # (x 14.7, 23.9, 14.1); a 1e-6 N push gives the unpushed figures (x 1.0).
    calm = tmp_path / "unpushed"
    assert main([*args, "--out", str(calm), "--set", "scenario.push_amplitude=0"]) == 0
    c = json.loads((calm / "summary.json").read_text())["metrics"]
    for planner, m in s["metrics"].items():
        assert m["cop_max"] > 5 * c[planner]["cop_max"], (planner, m["cop_max"], c[planner])
    assert s["metrics"]["zmp_preview"]["com_height_range"] < 1e-6  # height held by the PD
    for f in [
        "report.md",
        "cop_x.png",
        "cop_y.png",
        "nu.png",
        "com_height.png",
        "convergence.png",
        "config.toml",
    ]:
        assert (out / f).stat().st_size > 0, f
    assert "0.34" in (out / "report.md").read_text()  # the paper's figure is shown beside ours


def test_bad_override_is_a_clear_error(capsys):
    assert main(["config", "--set", "dmpc.n_s=99"]) == 2
    err = capsys.readouterr().err
    assert "dmpc.n_s" in err and "99" in err


def test_config_prints_resolved_toml(capsys):
    assert main(["config", "--set", "weights.mu=0.3"]) == 0
    assert "mu = 0.3" in capsys.readouterr().out


def test_plot_convergence(tmp_path, capsys):
    out = tmp_path / "c.png"
    assert main(["plot", "convergence", "--out", str(out), "--push", "0.0", "0.4"]) == 0
    assert out.stat().st_size > 0 and "iterations" in capsys.readouterr().out


@pytest.mark.parametrize("args", [["--help"], ["run", "--help"], ["bench", "--help"]])
def test_help(args):
    r = subprocess.run(
        [sys.executable, "-m", "jaxdmpc.cli", *args], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0 and "usage" in r.stdout


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["bench", "solver", "--repeats", "0"], "--repeats"),
        (["bench", "rollout", "--batch-sizes", "4", "0"], "--batch-sizes"),
        (["bench", "rollout", "--planner", "no_such_planner"], "--planner"),
        (["bench", "rollout", "--planner", "no/such/file.py:P"], "--planner"),
        (["plot", "convergence", "--time", "-1"], "--time"),
        (["plot", "convergence", "--time", "1e3"], "--time"),
        (["sweep", "configs/sweeps/tiny.toml", "--out", "README.md"], "--out"),  # a file
        (["sweep", "configs/sweeps/tiny.toml", "--num-processes", "2"], "--num-processes"),
        (["sweep", "configs/sweeps/tiny.toml", "--coordinator", "h:1"], "--coordinator"),
        (
            ["sweep", "configs/sweeps/tiny.toml", "--distributed", "--num-processes", "0"],
            "--num-processes",
        ),  # fmt: skip
        (
            [
                "sweep",
                "configs/sweeps/tiny.toml",
                "--distributed",
                "--num-processes",
                "1",
                "--process-id",
                "5",
            ],
            "--process-id",
        ),  # fmt: skip
        (["plot", "jaxdmpc"], "results.csv"),  # a folder, not a sweep's
    ],
)
def test_bad_flag_is_named(argv, flag, capsys):
    """A bad command-line value is an error naming the flag the user wrote, before any work."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert flag in err and "is invalid" in err, err


def test_plot_of_a_sweep_folder_without_its_summary_is_named(tmp_path, capsys):
    """A results.csv without the summary.json a finished sweep writes beside it."""
    (tmp_path / "results.csv").write_text("planner,mu\ndmpc,0.5\n")
    assert main(["plot", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "plot = " in err and "no summary.json" in err, err


def test_bench_rollout_takes_a_plug_in(monkeypatch):
    """``jaxdmpc bench rollout --planner path/file.py:NAME``: the spec reaches the benchmark as
    written (which checks it first, a bad one reported under ``--planner``: above) and names
    a Planner with a source digest for the JSON."""
    from jaxdmpc import planners
    from jaxdmpc.benchmarks import rollout

    seen = {}
    monkeypatch.setattr(rollout, "run", lambda **kw: seen.update(kw))
    spec = "experiments/dcm_planner.py:PLANNER"
    monkeypatch.chdir(REPO)
    assert main(["bench", "rollout", "--planner", spec, "--batch-sizes", "1"]) == 0
    assert seen["planner"] == spec and seen["batch_sizes"] == [1]
    assert isinstance(planners.get(spec), planners.Planner)
    assert planners.source_digest(spec) is not None  # what the JSON records
    # --repeats reaches the benchmark as given (it was capped at 5 without a word); without
    # it each benchmark has its own default
    assert seen["repeats"] == 5
    assert main(["bench", "rollout", "--planner", spec, "--repeats", "12"]) == 0
    assert seen["repeats"] == 12


def test_sweep_console_prints_mu_min_as_the_report_does(monkeypatch, capsys):
    """``jaxdmpc sweep`` prints mu_min as report.md does: three decimals (a friction of a
    linspace axis, ``mu = {start, stop, num}``, reads 0.400, not 0.39999999999999997), and
    "<= " where the grid's lowest friction already succeeds."""
    import numpy as np

    from jaxdmpc import sweep

    grid = [float(m) for m in np.linspace(0.15, 0.6, 10)]
    assert repr(grid[5]) == "0.39999999999999997"  # the value the full paper grid gives
    summary = {"rollouts": 2, "rollouts_per_s": 0.5, "axes": {"mu": grid},
               "mu_min": {"dmpc": {"1.0": grid[5], "2.0": None, "3.0": grid[0]}}}  # fmt: skip
    monkeypatch.setattr(sweep, "run_sweep", lambda *a, **kw: summary)
    monkeypatch.chdir(REPO)
    assert main(["sweep", "configs/sweeps/tiny.toml", "--out", "unused", "--no-progress"]) == 0
    line = [ln for ln in capsys.readouterr().out.splitlines() if "mu_min dmpc" in ln]
    assert line and line[0].split() == ["mu_min", "dmpc", "amp", "1.0:", "0.400", "amp", "2.0:",
                                        "none", "amp", "3.0:", "<=", "0.150"], line  # fmt: skip
    # with a push_jitter axis, each replicate's range beside it (the error bar)
    summary["mu_min_spread"] = {"dmpc": {"1.0": {"min": grid[4], "max": grid[5],
                                                 "replicates": 5, "none": 1}}}  # fmt: skip
    assert main(["sweep", "configs/sweeps/tiny.toml", "--out", "unused", "--no-progress"]) == 0
    line = [ln for ln in capsys.readouterr().out.splitlines() if "replicate, dmpc" in ln]
    assert line and line[0].endswith("amp 1.0: 0.350 to 0.400 +1 none (5)"), line


def test_console_line_names_failures():
    """The run's console line does not hide what summary.json flags: the columns print '-'
    for not measured, so non-finite runs and controller failures are named beside them."""
    from jaxdmpc.cli import _alarms

    assert _alarms({"fallen": False, "finite": True, "wbc_failed_steps": 0}) == ""
    line = _alarms({"fallen": True, "fall_time": 2.5, "stopped": True, "finite": False,
                    "solver_nonfinite_steps": 3, "planner_failed_calls": 2,
                    "wbc_failed_steps": 7, "contact_lost_steps": 4})  # fmt: skip
    for part in ("FELL at 2.50 s", "STOPPED", "NON-FINITE", "3 non-finite plans",
                 "2 failed planner calls", "7 failed whole-body QP steps",
                 "4 steps without ground contact"):  # fmt: skip
        assert part in line, (part, line)
