"""Sweeps: bad sweep files are refused naming the field; a 2 x 2 sweep end to end; a killed
sweep resumes to the same results; 2 host CPU devices give the results of 1; a checkpoint of
another sweep, precision or backend is refused; a corrupt latest one is skipped for the one
before."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
from known_problems import synthetic_rollout

from jaxdmpc.errors import ConfigError
from jaxdmpc.sweep import SweepError, SweepWarning, environment, grid, loads_sweep, run_sweep

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(REPO, "configs", "sweeps", "tiny.toml")


def _tiny(extra_axes: str = "", sets: str = "") -> str:
    text = open(TINY).read()
    if sets:
        text = text.replace('set = ["walk.n_steps=0"', f'set = [{sets}, "walk.n_steps=0"')
    return text + extra_axes


@pytest.mark.parametrize(
    ("axes", "field"),
    [
        ("spin = [1.0]\n", "axes.spin"),
        ("push_direction = []\n", "axes.push_direction"),
        ("push_time = {start = 0.0, stop = 0.0, num = 3}\n", "axes.push_time.stop"),
        ("mu_hat = [0.5, -0.1]\n", "axes.mu_hat"),
        ("n_s = [10, 41]\n", "axes.n_s"),
        ("seed = [0, 1]\n", "axes.seed"),  # no seed axis: it would only repeat rollouts
        ("n_b = [40, 20]\n", "axes.n_b"),  # n_b = 20 with n_s = 10: N = 20, not the 40 previewed
        ("n_t = [10, 0]\n", "axes.n_t"),
        ("push_time = [-0.3, 0.0]\n", "axes.push_time"),  # the push at 0.2 s would start at -0.1
        ("push_time = [0.4]\n", "axes.push_time"),  # it would start after the 0.6 s run
        # the bounds of a distribution are checked, not only this seed's draws
        (
            "push_time = {distribution = 'uniform', low = 0.0, high = 0.45, samples = 1}\n",
            "axes.push_time.high",
        ),
        (
            "push_time = {distribution = 'uniform', low = -0.3, high = 0.1, samples = 1}\n",
            "axes.push_time.low",
        ),
        (
            "mu_hat = {distribution = 'uniform', low = 0.5, high = 0.5, samples = 2}\n",
            "axes.mu_hat.high",
        ),  # fmt: skip
        (
            "mu_hat = {distribution = 'uniform', low = 0.2, high = 0.5, samples = 0}\n",
            "axes.mu_hat.samples",
        ),  # fmt: skip
        ("n_s = {distribution = 'uniform', low = 5, high = 40, samples = 2}\n", "axes.n_s"),
        ("mu_hat = [0.3, 0.5, 0.3]\n", "axes.mu_hat"),  # a repeat would weight the rates
        ("n_t = [10, 10]\n", "axes.n_t"),
        (
            "push_direction = {distribution = 'uniform', low = 'a', high = 1, samples = 2}\n",
            "axes.push_direction.low",
        ),
        ("push_direction = {start = [0], stop = 1, num = 2}\n", "axes.push_direction.start"),
        ("push_direction = {start = 0, stop = 1, num = true}\n", "axes.push_direction.num"),
        ("push_jitter = [0.0, 0.02]\n", "axes.push_jitter"),  # another push, not a replicate
        (
            "push_jitter = {distribution = 'uniform', low = -0.5, high = 1e-4, samples = 3}\n",
            "axes.push_jitter.low",
        ),
        ("push_jitter = [1e-4, 1e-4]\n", "axes.push_jitter"),
        # one walk twice: 1 + 1e-8 is 1 in float32, the precision the pushes reach the rollout
        ("push_jitter = [0.0, 1e-8]\n", "axes.push_jitter"),
        ("push_jitter = {start = -1e-9, stop = 1e-9, num = 3}\n", "axes.push_jitter"),
    ],
)
def test_bad_sweep_files_name_the_field(axes, field):
    with pytest.raises(ConfigError) as e:  # with the DMPC, so that horizon axes are meant
        loads_sweep(_tiny(axes).replace('["zmp_preview"]', '["dmpc", "zmp_preview"]'))
    assert e.value.field == field, str(e.value)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_random_axis_is_checked_on_its_bounds_whatever_the_seed(seed):
    """low = -0.05 is out of range whether or not this seed draws below 0 (tiny has a mu
    list: the friction estimate's axis, under the same rule)."""
    spec = 'mu_hat = {distribution = "uniform", low = -0.05, high = 0.5, samples = 3}\n'
    with pytest.raises(ConfigError) as e:
        loads_sweep(_tiny(spec, sets=f'"run.seed={seed}"'))
    assert (e.value.field, e.value.value) == ("axes.mu_hat.low", -0.05), str(e.value)
    assert "friction coefficients > 0" in str(e.value)
    ok = _tiny(spec.replace("-0.05", "0.05"), sets=f'"run.seed={seed}"')
    assert loads_sweep(ok).random_axes == ("mu_hat",)


def test_axes_that_would_only_repeat_rollouts_are_refused():
    with pytest.raises(ConfigError) as e:  # a repeated value, named
        loads_sweep(_tiny().replace("mu = [0.1, 0.5]", "mu = [0.3, 0.3]"))
    assert (e.value.field, e.value.value) == ("axes.mu", 0.3), str(e.value)
    # push directions modulo 360 deg, in a range too: 0 and 360 are one push
    for axis in ("push_direction = {start = 0, stop = 360, num = 5}\n",
                 "push_direction = [-90.0, 270.0]\n"):  # fmt: skip
        with pytest.raises(ConfigError, match="modulo 360") as e:
            loads_sweep(_tiny(axis))
        assert e.value.field == "axes.push_direction"
    assert loads_sweep(_tiny("push_direction = {start = 0, stop = 270, num = 4}\n")).axes[
        "push_direction"
    ] == (0.0, 90.0, 180.0, 270.0)
    # a horizon axis with baselines only (tiny: zmp_preview): they do not read it
    for axis in ("n_b = [40]\n", "n_s = [5, 40]\n", "n_t = [10, 20]\n"):
        with pytest.raises(ConfigError) as e:
            loads_sweep(_tiny(axis))
        assert e.value.field == f"axes.{axis[:3]}" and "no planner is 'dmpc'" in str(e.value)
    # push axes when every push amplitude is 0
    unpushed = _tiny().replace("push_amplitude = [0.0, 1.0]\n", "")
    for axis in ("push_direction = [0.0, 90.0]\n", "push_time = [0.0, 0.1]\n",
                 "push_jitter = [0.0, 1e-4]\n"):  # fmt: skip
        with pytest.raises(ConfigError) as e:
            loads_sweep(unpushed + axis, overrides=["scenario.push_amplitude=0"])
        assert e.value.field == f"axes.{axis.split()[0]}", str(e.value)
        assert "scenario.push_amplitude = 0" in str(e.value)
        with pytest.raises(ConfigError, match="every push amplitude is 0"):
            loads_sweep(unpushed + "push_amplitude = [0.0]\n" + axis)
        assert len(grid(loads_sweep(unpushed + axis))) == 2 * 2  # amplitude 1: pushed


def test_baselines_run_once_whatever_the_horizon_axes():
    """With the DMPC and a baseline, a horizon axis multiplies the DMPC's rollouts only."""
    import jaxdmpc.sweep as sweep_module

    sw = loads_sweep(_tiny("n_s = [5, 40]\n").replace('["zmp_preview"]', '["dmpc", "zmp_preview"]'))
    rows = grid(sw)
    dmpc = [r for r in rows if r["planner"] == "dmpc"]
    zmp = [r for r in rows if r["planner"] == "zmp_preview"]
    assert len(dmpc) == 2 * 2 * 2 and len(zmp) == 2 * 2
    assert {r["n_s"] for r in dmpc} == {5, 40} and {r["n_s"] for r in zmp} == {None}
    assert len({(r["mu"], r["push_amplitude"]) for r in zmp}) == len(zmp)
    assert all(list(r) == list(rows[0]) for r in rows)  # one set of CSV columns
    groups = {tuple(r.get(k) for k in sweep_module.STATIC_AXES) for r in rows}
    assert groups == {("dmpc", None, 5, None), ("dmpc", None, 40, None),
                      ("zmp_preview", None, None, None)}  # fmt: skip
    cfg, planner = sweep_module._group_config(sw, zmp[0])
    assert planner == "zmp_preview" and cfg.dmpc == sw.base.dmpc
    assert sweep_module._group_config(sw, dmpc[0])[0].dmpc.n_s == 5
    # a range of whole steps is a horizon axis (np.linspace's floats were refused as not
    # integers); one that falls between steps is still refused
    dm = _tiny("n_t = {start = 2, stop = 6, num = 3}\n").replace('["zmp_preview"]', '["dmpc"]')
    assert loads_sweep(dm).axes["n_t"] == (2, 4, 6)
    assert all(type(v) is int for v in loads_sweep(dm).axes["n_t"])
    with pytest.raises(ConfigError, match="integers"):
        loads_sweep(dm.replace("num = 3", "num = 4"))


def test_planners_and_name_are_reported_under_the_key_written():
    twice = '["zmp_preview", "zmp_preview"]'
    for planners, field, value in (
        ('["dmcp"]', "sweep.planners[0]", "dmcp"),
        (twice, "sweep.planners", "zmp_preview"),
    ):
        with pytest.raises(ConfigError) as e:
            loads_sweep(_tiny().replace('["zmp_preview"]', planners))
        assert (e.value.field, e.value.value) == (field, value), str(e.value)
    for name in ("../../etc", "a/b", "..", "tiny sweep", ""):
        with pytest.raises(ConfigError) as e:
            loads_sweep(_tiny().replace('name = "tiny"', f'name = "{name}"'))
        assert (e.value.field, e.value.value) == ("sweep.name", name), str(e.value)
    assert loads_sweep(_tiny().replace('name = "tiny"', 'name = "tiny-2.b_c"')).name == "tiny-2.b_c"


def test_mu_must_be_positive_and_sections_known():
    with pytest.raises(ConfigError, match="axes.mu "):
        loads_sweep(_tiny().replace("mu = [0.1, 0.5]", "mu = [0.0, 0.5]"))
    with pytest.raises(ConfigError, match="sweep.colour"):
        loads_sweep(_tiny().replace('name = "tiny"', 'name = "tiny"\ncolour = 1'))
    for old, new, field in (
        ('name = "tiny"', "name = 5", "sweep.name"),
        ('name = "tiny"', 'name = "tiny"\nbase = 3', "sweep.base"),
        ('planners = ["zmp_preview"]', 'planners = "zmp_preview"', "sweep.planners"),
    ):
        with pytest.raises(ConfigError) as e:
            loads_sweep(_tiny().replace(old, new))
        assert e.value.field == field, str(e.value)
    # axes of the pushes without a push would only repeat the same walk
    with pytest.raises(ConfigError) as e:
        loads_sweep(_tiny(), overrides=["scenario.pushes=[]"])
    assert e.value.field == "axes.push_amplitude", str(e.value)
    # a horizon axis whose every group keeps N = max(n_b, n_s) = 40 is fine
    dmpc = _tiny("n_s = [5, 40]\n").replace('["zmp_preview"]', '["dmpc"]')
    assert len(grid(loads_sweep(dmpc))) == 2 * 2 * 2


def test_grid_is_the_product_with_static_axes_first():
    sw = loads_sweep(_tiny("push_direction = {start = 0.0, stop = 90.0, num = 3}\n"))
    rows = grid(sw)
    # tiny: mu [0.1, 0.5] x push_amplitude [0, 1]; the unpushed walk once per mu
    assert len(rows) == 1 * 2 * (1 + 3) and list(rows[0]) == [
        "planner", "mu", "push_amplitude", "push_direction"
    ]  # fmt: skip


def test_an_unpushed_walk_runs_once_whatever_the_push_shape_axes():
    """Amplitude 0 reads neither the push direction nor its time: one row, None there."""
    import jaxdmpc.sweep as sweep_module

    sw = loads_sweep(_tiny("push_direction = [0.0, 90.0, 180.0]\npush_time = [0.0, 0.1]\n"))
    rows = grid(sw)
    unpushed = [r for r in rows if r["push_amplitude"] == 0]
    pushed = [r for r in rows if r["push_amplitude"] == 1]
    assert len(unpushed) == 2 and len(pushed) == 2 * 3 * 2
    assert all(r["push_direction"] is None and r["push_time"] is None for r in unpushed)
    assert {(r["push_direction"], r["push_time"]) for r in pushed} == {
        (d, s) for d in (0.0, 90.0, 180.0) for s in (0.0, 0.1)
    }
    assert len({tuple(r.values()) for r in rows}) == len(rows)  # no walk twice
    assert all(list(r) == list(rows[0]) for r in rows)  # one set of CSV columns
    cfg, _ = sweep_module._group_config(sw, rows[0])
    t = np.arange(0.0, 0.6, 0.01)
    assert not np.any(sweep_module._push_forces(cfg, t, unpushed[0]))
    # a pushed row: the push turned by its direction and moved by its time
    r = next(r for r in pushed if r["push_direction"] == 90.0 and r["push_time"] == 0.1)
    f = sweep_module._push_forces(cfg, t, r)
    f0 = sweep_module._push_forces(cfg, t, {**r, "push_direction": 0.0, "push_time": 0.0})
    k = np.flatnonzero(np.abs(f0).sum(axis=-1) > 0)
    assert k.size and np.allclose(f[k + 10, 1], f0[k, 0]) and np.allclose(f[k + 10, 0], -f0[k, 1])


def test_a_jitter_replicate_scales_every_push_and_skips_the_unpushed_walk():
    """push_jitter j multiplies every push's force by 1 + j; a walk of amplitude 0 comes
    once (None in its jitter column), as for the other push-shape axes."""
    import jaxdmpc.sweep as sweep_module

    sw = loads_sweep(_tiny("push_jitter = [-1e-4, 0.0, 1e-4]\n"))
    rows = grid(sw)
    unpushed = [r for r in rows if r["push_amplitude"] == 0]
    assert len(unpushed) == 2 and all(r["push_jitter"] is None for r in unpushed)
    assert len(rows) == 2 * (1 + 3)
    cfg, _ = sweep_module._group_config(sw, rows[0])
    t = np.arange(0.0, 0.6, 0.01)
    r = next(r for r in rows if r["push_jitter"] == 1e-4)
    f = sweep_module._push_forces(cfg, t, r)
    f0 = sweep_module._push_forces(cfg, t, {**r, "push_jitter": 0.0})
    assert np.abs(f0).max() > 0 and np.allclose(f, (1 + 1e-4) * f0, rtol=1e-12, atol=0)
    # a hair apart, and still apart in the float32 the rollout receives
    assert not np.array_equal(f.astype(np.float32), f0.astype(np.float32))
    assert not np.any(sweep_module._push_forces(cfg, t, unpushed[0]))


def _csv(path):
    with open(os.path.join(path, "results.csv")) as f:
        return list(csv.DictReader(f))


def _cli_env() -> dict:
    """Environment of a ``jaxdmpc`` subprocess: one CPU device, the tests' compile cache."""
    return dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        XLA_FLAGS="--xla_force_host_platform_device_count=1",
        JAX_COMPILATION_CACHE_DIR=os.path.join(REPO, ".jax_cache"),
    )


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "full"
    sw = loads_sweep(open(TINY).read())
    summary = run_sweep(sw, str(out), progress=False, devices=jax.devices()[:1])
    return sw, out, summary


def test_two_by_two_sweep_end_to_end(uninterrupted):
    sw, out, summary = uninterrupted
    rows = _csv(out)
    assert len(rows) == 4 and summary["rollouts"] == 4
    by = {(float(r["mu"]), float(r["push_amplitude"])): r for r in rows}
    assert float(by[(0.5, 0.0)]["success"]) == 1.0  # standing on mu = 0.5
    assert float(by[(0.5, 1.0)]["cop_rms"]) > float(by[(0.5, 0.0)]["cop_rms"])  # push seen
    for f in ("summary.json", "report.md", "success_zmp_preview.png", "mu_min.png",
              "nu_max_hist.png", "cop_vs_push.png"):  # fmt: skip
        assert (out / f).stat().st_size > 0, f
    assert "mu_min" in (out / "report.md").read_text()
    # jaxdmpc plot DIR redraws from the saved results
    from jaxdmpc.cli import main

    (out / "mu_min.png").unlink()
    assert main(["plot", str(out)]) == 0 and (out / "mu_min.png").exists()


def test_two_devices_give_the_results_of_one(uninterrupted, tmp_path):
    sw, out1, _ = uninterrupted
    assert len(jax.devices()) >= 2  # conftest: --xla_force_host_platform_device_count=2
    run_sweep(sw, str(tmp_path / "two"), progress=False, devices=jax.devices()[:2])
    a, b = _csv(out1), _csv(tmp_path / "two")
    assert a == b


def test_resume_after_sigkill_equals_uninterrupted(uninterrupted, tmp_path, monkeypatch):
    """A subprocess runs the sweep and is SIGKILLed once its first checkpoint exists; the
    resumed sweep's table is identical to the uninterrupted one; a resume of another sweep's
    checkpoint, or of a corrupted one, is refused."""
    sw, out1, _ = uninterrupted
    out = tmp_path / "killed"
    env = _cli_env()
    cmd = [sys.executable, "-m", "jaxdmpc.cli", "sweep", TINY, "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = out / "checkpoints"
    t0 = time.time()
    while time.time() - t0 < 400:
        if ckpt.exists() and any(p.name.isdigit() for p in ckpt.iterdir()):
            break
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "results.csv").exists(), "the sweep finished before the kill"
    assert any(p.name.isdigit() for p in ckpt.iterdir()), "killed before its first checkpoint"
    import jaxdmpc.sweep as sweep_module

    # What the resumed call must run: every chunk not wholly done at the kill, each padded to
    # the full chunk (run_sweep's grouping by the static axes and its chunking, with the
    # checkpoint's chunk size), and nothing else.
    rows = grid(sw)
    mgr = sweep_module._checkpoint_manager(str(out))
    _, _, done_at_kill, meta = sweep_module._restore(mgr, sw, len(rows))
    mgr.close()
    chunk = int(meta["per_device"])  # one device
    groups: dict[tuple, list[int]] = {}
    for i, r in enumerate(rows):
        groups.setdefault(tuple(r.get(k) for k in sweep_module.STATIC_AXES), []).append(i)
    todo = [idxs[k : k + chunk] for idxs in groups.values() for k in range(0, len(idxs), chunk)]
    expected = chunk * sum(not done_at_kill[c].all() for c in todo)
    passed = []  # rollouts (batch rows) handed to the group functions by the resumed call
    make_group_fn = sweep_module._make_group_fn

    def counting_make_group_fn(*args, **kwargs):
        fn = make_group_fn(*args, **kwargs)

        def counted(mu, mu_hat, push, schedule):
            passed.append(int(mu.shape[0]))
            return fn(mu, mu_hat, push, schedule)

        return counted

    with monkeypatch.context() as mp:
        mp.setattr(sweep_module, "_make_group_fn", counting_make_group_fn)
        summary = run_sweep(sw, str(out), resume=True, progress=False, devices=jax.devices()[:1])
    assert 0 < summary["resumed_from"] < len(_csv(out1))  # it did resume, midway
    assert summary["resumed_from"] == int(done_at_kill.sum()) and summary["chunk"] == chunk
    assert 0 < expected < len(rows) and sum(passed) == expected, (passed, done_at_kill)
    # the ledger carries the killed call's count over: both calls together, once each
    assert summary["rollouts_computed"] == len(_csv(out1))
    assert _csv(out) == _csv(out1)

    other = loads_sweep(open(TINY).read().replace("mu = [0.1, 0.5]", "mu = [0.2, 0.5]"))
    with pytest.raises(SweepError, match="another sweep"):
        run_sweep(other, str(out), resume=True, progress=False, devices=jax.devices()[:1])
    # another chunk is another sweep, and the refusal says so (its line was dropped as a
    # comment: the message ended in nothing)
    rechunked = loads_sweep(open(TINY).read().replace("chunk = 1", "chunk = 2"))
    with pytest.raises(SweepError, match="was 'chunk 1'; now 'chunk 2'"):
        run_sweep(rechunked, str(out), resume=True, progress=False, devices=jax.devices()[:1])
    # the library's code changed between the runs (a development tree's edit: the version
    # number is the same): refused, the table would mix two codes
    with monkeypatch.context() as mp:
        mp.setattr(sweep_module, "library_digest", lambda: "0" * 64)
        with pytest.raises(SweepError, match="jaxdmpc code of digest"):
            run_sweep(sw, str(out), resume=True, progress=False, devices=jax.devices()[:1])
    with pytest.raises(SweepError, match="--resume"):
        run_sweep(sw, str(out), progress=False, devices=jax.devices()[:1])
    with monkeypatch.context() as mp:  # a checkpoint whose metrics meant something else
        mp.setattr(sweep_module, "RESULTS_FORMAT", sweep_module.RESULTS_FORMAT + 1)
        with pytest.raises(SweepError, match="format"):
            run_sweep(sw, str(out), resume=True, progress=False, devices=jax.devices()[:1])
    # a corrupt latest checkpoint: resumed from the one before, to the same table, with the
    # next save after the corrupt step (orbax saves no step at or before its latest)
    bad = tmp_path / "corrupt"
    shutil.copytree(out, bad)
    (bad / "results.csv").unlink()
    steps = _steps(bad)
    _corrupt(bad / "checkpoints" / str(steps[-1]))
    with pytest.warns(SweepWarning, match=f"checkpoint {steps[-1]} .* unusable"):
        summary = run_sweep(sw, str(bad), resume=True, progress=False, devices=jax.devices()[:1])
    assert 0 < summary["resumed_from"] < len(rows) and _csv(bad) == _csv(out1)
    assert _steps(bad)[-1] == steps[-1] + 1
    for step in steps:  # every checkpoint corrupt: nothing to resume from
        _corrupt(out / "checkpoints" / str(step))
    with pytest.warns(SweepWarning), pytest.raises(SweepError, match="corrupt or partial"):
        run_sweep(sw, str(out), resume=True, progress=False, devices=jax.devices()[:1])


def _steps(out) -> list[int]:
    return sorted(int(p.name) for p in (out / "checkpoints").iterdir() if p.name.isdigit())


def _corrupt(step_dir) -> None:
    for root, _, files in os.walk(step_dir):
        for f in files:
            p = os.path.join(root, f)
            if os.path.getsize(p) > 0:
                with open(p, "r+b") as fh:
                    fh.write(b"\x00garbage\x00")


def _checkpoints(out, sw, steps=(1,), env=None) -> None:
    """Checkpoints of ``sw`` in ``out`` as run_sweep writes them, without a rollout: step k
    with its first k rows done (every metric k). ``env``: see ``_save``."""
    import numpy as np

    import jaxdmpc.sweep as sweep_module

    n = len(grid(sw))
    mgr = sweep_module._checkpoint_manager(str(out))
    for k in steps:
        values = np.full((n, len(sweep_module.METRICS)), np.nan)
        values[:k] = k
        done = np.arange(n) < k
        extra = {"per_device": 1, "compute_s": 1.0, "computed": k}
        sweep_module._save(mgr, k, sw, values, done, extra, env)
    mgr.close()


def _restore(out, sw, env=None):
    import jaxdmpc.sweep as sweep_module

    mgr = sweep_module._checkpoint_manager(str(out))
    try:
        return sweep_module._restore(mgr, sw, len(grid(sw)), env)
    finally:
        mgr.close()


def test_resume_without_a_checkpoint_says_so(tmp_path, monkeypatch):
    """--resume into a folder with no checkpoint (a mistyped --out, or a run killed before
    its first save) starts from the first rollout, with a warning naming the folder."""
    import jaxdmpc.sweep as sweep_module

    class Stop(Exception):
        pass

    def stop(*_):
        raise Stop

    monkeypatch.setattr(sweep_module, "walk_setup", stop)  # no rollout: stop at the setup
    sw = loads_sweep(open(TINY).read())
    with pytest.warns(SweepWarning, match=r"checkpoints holds no checkpoint"), pytest.raises(Stop):
        run_sweep(sw, str(tmp_path / "new"), resume=True, progress=False)


def test_resume_refuses_another_matmul_precision_or_backend(tmp_path):
    """A checkpoint records the float32 product precision and the backend; a resume under
    another refuses, naming the key and both values (no rollout is run)."""
    sw = loads_sweep(open(TINY).read())
    cpu = jax.devices()[:1]
    with jax.default_matmul_precision("tensorfloat32"):
        _checkpoints(tmp_path / "tf32", sw, env=environment(cpu))
    with pytest.raises(SweepError) as e:
        run_sweep(sw, str(tmp_path / "tf32"), resume=True, progress=False, devices=cpu)
    assert "matmul_precision = 'tensorfloat32'" in str(e.value)
    assert "matmul_precision = 'highest (true_float32)'" in str(e.value)
    _checkpoints(tmp_path / "gpu", sw, env=dict(environment(cpu), backend="gpu"))
    with pytest.raises(SweepError, match="backend = 'gpu', this run has backend = 'cpu'"):
        run_sweep(sw, str(tmp_path / "gpu"), resume=True, progress=False, devices=cpu)
    # what _save records by default, and a resume of the same accepts without a warning
    _checkpoints(tmp_path / "same", sw)
    step, _, done, meta = _restore(tmp_path / "same", sw)
    assert step == 1 and done.sum() == 1 and meta["matmul_precision"] == "highest (true_float32)"
    assert {k: meta[k] for k in environment()} == environment()


def test_resume_warns_on_other_versions_and_takes_unrecorded_checkpoints(tmp_path):
    sw = loads_sweep(open(TINY).read())
    env = environment()
    _checkpoints(tmp_path / "v", sw, env=dict(env, jax="0.0.1", device_kind="TPU v9"))
    with pytest.warns(SweepWarning, match=r"device_kind 'TPU v9' -> 'cpu', jax '0.0.1' ->"):
        assert _restore(tmp_path / "v", sw, env)[0] == 1
    # a checkpoint of a version that recorded none of it: resumed (no work lost), with a note
    _checkpoints(tmp_path / "old", sw, env={})
    with pytest.warns(SweepWarning, match="does not record the float32 product precision"):
        step, values, done, _ = _restore(tmp_path / "old", sw, env)
    assert step == 1 and done.sum() == 1 and values[0, 0] == 1


def test_a_corrupt_latest_checkpoint_resumes_from_the_one_before(tmp_path):
    sw = loads_sweep(open(TINY).read())
    _checkpoints(tmp_path, sw, steps=(1, 2))
    _corrupt(tmp_path / "checkpoints" / "2")
    with pytest.warns(SweepWarning, match=r"checkpoint 2 in .* is unusable \(corrupt or partial"):
        step, values, done, _ = _restore(tmp_path, sw)
    assert step == 1 and done.sum() == 1 and values[0, 0] == 1
    _corrupt(tmp_path / "checkpoints" / "1")
    with pytest.warns(SweepWarning), pytest.raises(SweepError) as e:
        _restore(tmp_path, sw)
    assert "checkpoint 2: corrupt" in str(e.value) and "checkpoint 1: corrupt" in str(e.value)
    assert "delete the checkpoints folder" in str(e.value)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(900)
def test_two_processes_under_jax_distributed_give_the_results_of_one(uninterrupted, tmp_path):
    """Two processes (one CPU device each) started with ``jaxdmpc sweep --distributed``, as
    on two hosts: every chunk is split over both, the metrics gathered; process 0 writes the
    same table as the single-process sweep."""
    sw, out1, _ = uninterrupted
    out = tmp_path / "hosts"
    env = _cli_env()
    port = _free_port()
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "jaxdmpc.cli",
                "sweep",
                TINY,
                "--out",
                str(out),
                "--no-progress",
                "--distributed",
                "--coordinator",
                f"localhost:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
            ],  # fmt: skip
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    logs = [p.communicate(timeout=800)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(x[-3000:] for x in logs)
    assert _csv(out) == _csv(out1)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["devices"] == 2


def _row(planner, mu, amp, success, not_converged=0):
    return {"planner": planner, "mu": mu, "push_amplitude": amp, "success": float(success),
            "fallen": float(not success), "nu_max": 0.3, "cop_rms_critical": 0.02,
            "wbc_not_converged_steps": float(not_converged), "wbc_failed_steps": 0.0}  # fmt: skip


def test_mu_min_of_a_grid_and_of_random_draws():
    from jaxdmpc.sweep_report import MAX_LEVELS, binned, mu_min

    # grid: succeeds from mu 0.4 up at amplitude 1, never at amplitude 2
    table = [_row("dmpc", m, a, m >= 0.4 and a < 2) for m in (0.2, 0.3, 0.4, 0.5) for a in (1, 2)]
    assert mu_min(table) == {"dmpc": {"1": 0.4, "2": None}}
    # a random amplitude axis (40 distinct draws) is binned into MAX_LEVELS columns
    rand = [_row("dmpc", 0.2 + 0.01 * i, 0.1 * i, i >= 20) for i in range(40)]
    random = ("mu", "push_amplitude")
    assert len({r["push_amplitude"] for r in binned(rand, "push_amplitude", random)}) == MAX_LEVELS
    # ... but a grid axis keeps its levels, however many
    assert len({r["push_amplitude"] for r in binned(rand, "push_amplitude")}) == 40
    got = mu_min(rand, random)["dmpc"]
    assert len(got) == MAX_LEVELS
    # bins of draws 0-3 fail at every sampled mu; from draw 20 every one succeeds
    assert list(got.values())[0] is None and list(got.values())[-1] == pytest.approx(0.56)


def test_mu_min_spread_over_jitter_replicates(tmp_path, monkeypatch):
    """Each replicate's mu_min, lowest to highest (the error bar), beside the grid's mu_min
    over every replicate together (the conservative figure, the spread's top)."""
    from jaxdmpc.sweep_report import figures, format_spread, mu_min, mu_min_spread, write_report

    # replicate j holds from mu_lo[j] up at amplitude 1; at amplitude 2 only replicate 0.0
    # holds, from mu 0.5; the unpushed walk (jitter None) is no replicate
    mu_lo = {-1e-4: 0.3, 0.0: 0.4, 1e-4: 0.3}
    table = [_row("dmpc", m, 1, m >= mu_lo[j]) | {"push_jitter": j}
             for m in (0.2, 0.3, 0.4, 0.5) for j in mu_lo]  # fmt: skip
    table += [_row("dmpc", m, 2, j == 0.0 and m >= 0.5) | {"push_jitter": j}
              for m in (0.2, 0.3, 0.4, 0.5) for j in mu_lo]  # fmt: skip
    table += [_row("dmpc", m, 0, True) | {"push_jitter": None} for m in (0.2, 0.3, 0.4, 0.5)]
    spread = mu_min_spread(table)
    assert spread == {"dmpc": {
        "1": {"min": 0.3, "max": 0.4, "replicates": 3, "none": 0},
        "2": {"min": 0.5, "max": 0.5, "replicates": 3, "none": 2},
    }}  # fmt: skip
    # the conservative figure is the top of the spread where every replicate has one
    assert mu_min(table)["dmpc"] == {"0": 0.2, "1": 0.4, "2": None}
    assert format_spread(spread["dmpc"]["1"]) == "0.300 to 0.400 (3)"
    assert format_spread(spread["dmpc"]["1"], lowest=0.3) == "<= 0.300 to 0.400 (3)"
    assert format_spread(spread["dmpc"]["2"]) == "0.500 +2 none (3)"
    assert format_spread({"min": None, "max": None, "replicates": 2, "none": 2}) == "none (2)"
    assert mu_min_spread([r | {"push_jitter": None} for r in table]) is None  # no jitter axis
    summary = {"name": "t", "rollouts": len(table), "duration_s": 1.0, "devices": 1,
               "device_kind": "cpu", "wall_time_s": 1.0, "rollouts_per_s": 2.0, "chunk": 2,
               "hash": "x", "axes": {"mu": [0.2, 0.3, 0.4, 0.5]},
               "per_planner": {}, "mu_min": mu_min(table), "mu_min_spread": spread}  # fmt: skip
    text = write_report(str(tmp_path), summary, table, figs=[])
    assert "| dmpc | 0.300 to 0.400 (3) | 0.500 +2 none (3) |" in text
    # the figure: one bar per amplitude with a replicate's mu_min, the open triangle where
    # some replicates hold on no floor (amplitude 2: the conservative point is none)
    import jaxdmpc.sweep_report as report

    drawn = {}
    monkeypatch.setattr(report, "save", lambda fig, path: drawn.setdefault(
        os.path.basename(path), fig) and path)  # fmt: skip
    figures(str(tmp_path), table)
    ax = drawn["mu_min.png"].axes[0]
    (bars,) = ax.collections
    segs = sorted((round(float(x0), 3), y0, y1) for (x0, y0), (_, y1) in bars.get_segments())
    assert segs == [(1.0, 0.3, 0.4), (2.0, 0.5, 0.5)]
    tri = [ln for ln in ax.lines if ln.get_marker() == "^"]
    assert len(tri) == 1 and list(tri[0].get_xdata()) == [2.0]
    # read back from results.csv (None as "", numbers as floats): the same spread
    from jaxdmpc.sweep import read_results, write_results

    cols = ("planner", "mu", "push_amplitude", "push_jitter", "success", "fallen")
    write_results(str(tmp_path), [{k: r[k] for k in cols} for r in table])
    back = mu_min_spread(read_results(str(tmp_path)))  # the amplitudes now floats: "1.0"
    assert list(back["dmpc"]) == ["1.0", "2.0"]
    assert list(back["dmpc"].values()) == list(spread["dmpc"].values())


def test_mu_min_spread_bins_a_random_amplitude_as_mu_min_does():
    """Every replicate's amplitudes fall in the bins of the whole table: the spread's columns
    are mu_min's (bins taken per replicate would differ with its draws)."""
    from jaxdmpc.sweep_report import MAX_LEVELS, mu_min, mu_min_spread

    rng = np.random.default_rng(0)
    amps = rng.uniform(0.5, 3.0, 30)
    table = [_row("dmpc", m, float(a), m >= 0.2 * a) | {"push_jitter": j}
             for m in (0.2, 0.4, 0.6) for a in amps for j in (-1e-4, 1e-4)]  # fmt: skip
    random = ("push_amplitude",)
    spread, grid_min = mu_min_spread(table, random), mu_min(table, random)
    assert list(spread["dmpc"]) == list(grid_min["dmpc"]) and len(spread["dmpc"]) == MAX_LEVELS
    # with both replicates alike, the spread is one value, the grid's
    for a, c in spread["dmpc"].items():
        assert c["min"] == c["max"] == grid_min["dmpc"][a] and c["replicates"] == 2


def test_report_compares_planners_on_the_walks_all_kept_and_nu_where_uncapped(tmp_path):
    """The critical CoP median is over the pushes every planner withstood (a planner falling on
    the hardest push does not drop its worst case), max nu's at the highest floor friction
    (below a planner's demand MJX reads nu = mu: pooled, the median says the grid)."""
    from jaxdmpc.sweep_report import nu_rows, per_planner, stood_cells, write_report

    def row(planner, mu, amp, cop, fallen=False, demand=0.3):
        r = _row(planner, mu, amp, not fallen)
        return r | {"cop_rms_critical": np.nan if fallen else cop, "nu_max": min(demand, mu)}

    table = []
    for mu in (0.2, 0.3, 0.5):
        table += [row("a", mu, 1, 0.010, demand=0.25), row("a", mu, 2, 0.020, demand=0.25),
                  row("a", mu, 3, 0.005, fallen=True, demand=0.25),
                  row("b", mu, 1, 0.012, demand=0.34), row("b", mu, 2, 0.022, demand=0.34),
                  row("b", mu, 3, 0.030, demand=0.34)]  # fmt: skip
    assert stood_cells(table) == {(mu, None, a, None, None, None) for mu in (0.2, 0.3, 0.5)
                                  for a in (1, 2)}  # fmt: skip
    per = per_planner(table)
    # b over amplitudes 1 and 2 only (a fell at 3): 0.012 / 0.022 at every mu
    assert per["a"]["cop_rms_critical_median"] == pytest.approx(0.015)
    assert per["b"]["cop_rms_critical_median"] == pytest.approx(0.017)
    assert per["a"]["cop_rms_critical_walks"] == per["b"]["cop_rms_critical_walks"] == 6
    # over b's own standing walks the median would be 0.022: b would look worse than it is
    assert np.median([r["cop_rms_critical"] for r in table if r["planner"] == "b"]) == 0.022
    rows, top = nu_rows(table)
    assert top == 0.5 and {r["mu"] for r in rows} == {0.5}
    assert per["a"]["nu_max_median"] == pytest.approx(0.25) and per["a"]["nu_mu"] == 0.5
    assert per["b"]["nu_max_median"] == pytest.approx(0.34)  # pooled: 0.30, the grid's middle
    assert per["b"]["nu_max_capped_share"] == 0.0
    low = [r for r in table if r["mu"] < 0.5]  # topped at 0.3: b's demand is over the cap
    assert per_planner(low)["b"]["nu_max_capped_share"] == 1.0
    summary = {"name": "t", "rollouts": len(table), "duration_s": 1.0, "devices": 1,
               "device_kind": "cpu", "wall_time_s": 1.0, "rollouts_per_s": 2.0, "chunk": 2,
               "hash": "x", "axes": {"mu": [0.2, 0.3, 0.5]}, "per_planner": per,
               "mu_min": None}  # fmt: skip
    text = write_report(str(tmp_path), summary, table)
    assert "| b | 9 |" in text and "0.340 (0.5; 0%) | 17.0 (6) |" in text
    # a walk that stood because the loop held the robot after its planner failed (NaN plan)
    # is not a push withstood: its cell leaves the medians, as a fall's does
    held = [r | {"planner_failed_calls": 40.0} if (r["planner"], r["push_amplitude"]) == ("b", 2)
            else r for r in table]  # fmt: skip
    assert stood_cells(held) == {(mu, None, 1, None, None, None) for mu in (0.2, 0.3, 0.5)}
    assert per_planner(held)["a"]["cop_rms_critical_median"] == pytest.approx(0.010)


def test_report_warns_when_the_whole_body_qp_did_not_converge(tmp_path):
    from jaxdmpc.sweep_report import per_planner, write_report

    table = [_row("dmpc", m, 1.0, True, not_converged=900) for m in (0.4, 0.5)]
    summary = {"name": "t", "rollouts": 2, "duration_s": 1.0, "devices": 1,
               "device_kind": "cpu", "wall_time_s": 1.0, "rollouts_per_s": 2.0, "chunk": 2,
               "hash": "x", "axes": {"mu": [0.4, 0.5]}, "per_planner": per_planner(table),
               "mu_min": None}  # fmt: skip
    assert "did not converge in a median of 900 steps" in write_report(
        str(tmp_path), summary, table
    )
    healthy = [dict(r, wbc_not_converged_steps=0.0) for r in table]
    assert "Warning" not in write_report(str(tmp_path), summary, healthy)
    # the ADMM QP may miss its tolerance in under 1 % of the steps (1 of 3400 on the main job):
    # 33 of 3400 pass, 34 warn
    admm = dict(summary, wbc_solver="admm", control_steps=3400)
    few = [dict(r, wbc_not_converged_steps=33.0) for r in table]
    assert "Warning" not in write_report(str(tmp_path), admm, few)
    edge = [dict(r, wbc_not_converged_steps=34.0) for r in table]
    assert "median of 34 steps" in write_report(str(tmp_path), admm, edge)
    assert "Warning" in write_report(str(tmp_path), summary, few)
    text = write_report(str(tmp_path), admm, table)
    assert "median of 900 steps" in text and "`wbc.admm_iter` and `wbc.admm_tol`" in text
    # summarise gives the report the solver and the walk's control steps it judges by
    from jaxdmpc.sweep import load_sweep
    from jaxdmpc.sweep_report import summarise

    sw = load_sweep(os.path.join(REPO, "configs", "sweeps", "wbc_admm_cpu.toml"))
    got = summarise(sw, table, wall=1.0, n_dev=1, chunk=4)
    assert got["wbc_solver"] == "admm" and got["control_steps"] == 3400  # 6.8 s at 2 ms


def test_a_redrawn_report_keeps_the_researchers_notes(tmp_path):
    from jaxdmpc.sweep_report import NOTES_HEADING, per_planner, write_report

    table = [_row("dmpc", m, 1.0, True) for m in (0.4, 0.5)]
    summary = {"name": "t", "rollouts": 2, "duration_s": 1.0, "devices": 1,
               "device_kind": "cpu", "wall_time_s": 1.0, "rollouts_per_s": 2.0, "chunk": 2,
               "hash": "x", "axes": {"mu": [0.4, 0.5]}, "per_planner": per_planner(table),
               "mu_min": None}  # fmt: skip
    first = write_report(str(tmp_path), summary, table)
    assert NOTES_HEADING not in first
    notes = f"{NOTES_HEADING}\n\nRun on the CPU; mu_min agrees with the paper.\n"
    with open(tmp_path / "report.md", "a") as f:
        f.write("\n" + notes)
    summary["wall_time_s"] = 3.0  # a redraw with a changed summary: generated part anew
    again = write_report(str(tmp_path), summary, table)
    assert again.endswith(notes) and again.count(NOTES_HEADING) == 1
    assert "in 3.0 s" in again and "in 1.0 s" not in again
    assert (tmp_path / "report.md").read_text() == again


def test_success_needs_healthy_controllers_and_finite_slips():
    from jaxdmpc.sweep import METRICS, success

    ok = {k: 0.0 for k in METRICS} | {"finite": 1.0, "foot_slip_left": 0.01,
                                       "foot_slip_right": 0.01}  # fmt: skip
    assert success(ok)
    for bad in ({"planner_failed_calls": 3.0}, {"wbc_failed_steps": 1.0}, {"finite": 0.0},
                {"stopped": 1.0}, {"fallen": 1.0}, {"foot_slip_right": 0.03},
                {"foot_slip_left": float("nan")}, {"foot_slip_right": float("nan")},
                {"planner_failed_calls": float("nan")}, {"wbc_failed_steps": float("nan")},
                {"finite": float("nan")}):  # fmt: skip
        assert not success(ok | bad), bad
    # creep (foot_travel_*) is not a slip
    assert success(ok | {"foot_travel_left": 0.5, "foot_travel_right": 0.5})


def test_slips_are_read_from_the_friction_pyramid_not_from_nu():
    """foot_slip_* is the travel of a loaded sole while its friction is saturated, foot_travel_*
    its travel while loaded at all (slip and creep), slip_time the time with a loaded sole
    saturated; nu at the floor's mu (what a pyramidal cone allows at most) is no slip."""
    import numpy as np

    from jaxdmpc import gait
    from jaxdmpc.gait import WalkPlan
    from jaxdmpc.metrics import FRICTION_SATURATED, LOADED_FORCE, closed_loop_metrics

    T, dt = 500, 0.002
    ref = gait.sample(WalkPlan(), np.arange(T) * dt)
    ff = np.zeros((T, 2, 3))
    ff[..., 2] = 100.0
    ff[450:, 1, 2] = 0.5 * LOADED_FORCE  # the right sole unloaded at the end
    fv = np.zeros((T, 2, 3))
    fv[:, 0, 0] = 0.05  # the left sole creeps at 5 cm/s throughout
    fv[280:320, 1, 1] = 0.1  # the right one slides for 40 steps
    fv[450:, 1, 1] = 0.2  # ... and moves while unloaded
    use = np.full((T, 2), 0.6)
    use[:50] = 1.0  # saturated while the soles settle (the first 0.1 s): not counted
    use[200:300, 0] = 1.0  # left: saturated for 0.2 s
    use[250:260, 0] = FRICTION_SATURATED - 1e-4  # ... but for 10 steps just under
    use[280:320, 1] = 1.0  # right: saturated, partly at the same steps as the left
    use[450:, 1] = 1.0  # right: saturated while unloaded: no slip
    roll = synthetic_rollout(
        T, ref, foot_force=ff, foot_vel=fv, friction_use=use, nu=np.full(T, 0.5)
    )
    m = closed_loop_metrics(roll, ref.zmp, ref, dt, [], 0.5)
    assert m["foot_slip_left"] == pytest.approx(0.05 * 90 * dt)
    assert m["foot_travel_left"] == pytest.approx(0.05 * (T - 50) * dt)
    assert m["foot_slip_right"] == pytest.approx(0.1 * 40 * dt)
    assert m["foot_travel_right"] == pytest.approx(0.1 * 40 * dt)
    # the time with at least one sole saturated: 90 left steps and 20 more of the right's
    assert m["slip_time"] == pytest.approx(110 * dt)
    assert m["nu_max"] == pytest.approx(0.5)


def test_critical_window_metrics_are_not_measured_without_a_push():
    """An unpushed walk has no critical window: None (NaN in a table), not a perfect 0."""
    import numpy as np

    from jaxdmpc import gait
    from jaxdmpc.gait import WalkPlan
    from jaxdmpc.metrics import closed_loop_metrics

    T, dt = 500, 0.002
    plan = WalkPlan()
    ref = gait.sample(plan, np.arange(T) * dt)
    roll = synthetic_rollout(T, ref)
    m = closed_loop_metrics(roll, ref.zmp, ref, dt, [], 0.5)
    assert m["cop_rms_critical"] is None and m["nu_max_critical"] is None
    assert m["cop_rms"] > 0.005
    pushed = closed_loop_metrics(roll, ref.zmp, ref, dt, [0.4], 0.5)
    assert pushed["cop_rms_critical"] > 0.005 and pushed["nu_max_critical"] == pytest.approx(0.2)
    # a walk that fell before its push is not credited with a perfect critical window
    fell = synthetic_rollout(T, ref, fallen=np.arange(T) >= 150)
    m = closed_loop_metrics(fell, ref.zmp, ref, dt, [0.4], 0.5)
    assert m["fallen"] and m["cop_rms_critical"] is None


def test_random_axes_are_known():
    spec = 'push_direction = {distribution = "uniform", low = 0, high = 90, samples = 2}\n'
    assert loads_sweep(_tiny(spec)).random_axes == ("push_direction",)
    assert loads_sweep(_tiny()).random_axes == ()


@pytest.mark.parametrize(
    "path", sorted(os.listdir(os.path.join(REPO, "configs", "sweeps"))), ids=lambda p: p
)
def test_every_shipped_sweep_loads(path, monkeypatch):
    from jaxdmpc.sweep import load_sweep

    monkeypatch.chdir(REPO)  # where they run from (dcm_plugin_cpu names a file relative to it)
    sw = load_sweep(os.path.join(REPO, "configs", "sweeps", path))
    assert len(grid(sw)) >= 1


def test_a_sweep_of_a_plugin_planner_named_by_its_import_spec(tmp_path):
    """The example plug-in (experiments/dcm_planner.py, a copy), named in sweep.planners by its
    file spec, beside a built-in: it is swept, tabled, reported and plotted (its heatmap under
    a file-safe name); a bad spec in the list is refused naming its place; a resume is refused
    once the plug-in's source has changed."""
    src = tmp_path / "my_dcm.py"  # a copy: its code is changed below
    shutil.copy(os.path.join(REPO, "experiments", "dcm_planner.py"), src)
    spec = f"{src}:PLANNER"
    text = (
        open(TINY)
        .read()
        .replace('planners = ["zmp_preview"]', f'planners = ["zmp_preview", "{spec}"]')
        .replace("mu = [0.1, 0.5]", "mu = [0.5]")
        .replace("push_amplitude = [0.0, 1.0]", "push_amplitude = [1.0]")
    )
    with pytest.raises(ConfigError, match=r"sweep\.planners\[1\]"):
        loads_sweep(text.replace(spec, "math:pi"))
    sw = loads_sweep(text)
    out = tmp_path / "out"
    summary = run_sweep(sw, str(out), progress=False, devices=jax.devices()[:1])
    rows = _csv(out)
    assert sorted(r["planner"] for r in rows) == sorted(["zmp_preview", spec])
    assert all(float(r["success"]) == 1.0 for r in rows), rows  # a 30 N push on mu 0.5
    assert set(summary["per_planner"]) == {"zmp_preview", spec}
    from jaxdmpc.planners import file_stem

    assert (out / f"success_{file_stem(spec)}.png").stat().st_size > 0
    assert spec in (out / "report.md").read_text()
    # resuming after the plug-in's code changed is refused: the table would mix two planners
    run_sweep(sw, str(out), progress=False, devices=jax.devices()[:1], resume=True)
    with open(src, "a") as f:
        f.write("\nK_DCM = 2.0\n")
    with pytest.raises(SweepError, match="source digest"):
        run_sweep(sw, str(out), progress=False, devices=jax.devices()[:1], resume=True)
