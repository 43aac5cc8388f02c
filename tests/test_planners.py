"""A planner of one's own (jaxdmpc.planners): resolution and its errors, the reduced-model loop
against the built-in it re-implements, the NaN guard, the example DCM planner in the main job.

(The MJX closed loop's plug-in path: tests/test_closed_loop.py; a sweep of a plug-in:
tests/test_sweep.py.)
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from known_problems import lmpc_plugin

from jaxdmpc import planners, reduced_sim
from jaxdmpc.config import Config, RunConfig, load_config
from jaxdmpc.errors import ConfigError
from jaxdmpc.planners import Command, Planner
from jaxdmpc.problem import DMPCConfig, default_weights

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DCM = os.path.join(REPO, "experiments", "dcm_planner.py") + ":PLANNER"
Z_C = 0.53  # m, the iCub's CoM height (configs/default.toml)
R = 1e-6  # the linear MPC's jerk weight (reduced_sim.rollout's default lmpc_r)


@pytest.fixture
def registered():
    names = []

    def reg(name, p):
        planners.register(name, p)
        names.append(name)
        return name

    yield reg
    for n in names:
        planners.unregister(n)


def _walk(T=160):
    """A walk of the default scenario on the reduced model, T steps: (zmp_ref, forces, c0,
    support) as the main job builds them."""
    from jaxdmpc import comparison, support

    cfg = load_config(None, [])
    ref, _, forces, c0 = comparison.prepare(cfg)
    seg = tuple(jnp.asarray(x, jnp.float32) for x in support.segments(ref))
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return f32(ref.zmp), f32(forces[:T]), f32(c0), seg


def _reduced(planner, walk):
    zmp, forces, c0, seg = walk
    rec = reduced_sim.rollout(
        planner, DMPCConfig(), default_weights(jnp.float32), zmp, forces, c0, Z_C, None, R,
        support=seg,
    )  # fmt: skip
    return jax.tree.map(np.asarray, rec)


# ------------------------------------------------------------------------------- resolution
def test_builtin_and_registered_names_and_import_specs_resolve(registered):
    assert planners.get("dmpc") == "dmpc"
    p = lmpc_plugin()
    registered("mine", p)
    assert planners.get("mine") is p
    ex = planners.get(DCM)
    assert isinstance(ex, Planner) and planners.get(DCM) is ex  # imported once
    assert planners.label(DCM) == "DCM tracking (example plug-in)"
    assert planners.label("mine") == "mine"
    cfg = Config(run=RunConfig(planners=("dmpc", "mine", DCM)))
    assert cfg.run.planners == ("dmpc", "mine", DCM)
    assert planners.file_stem(DCM).endswith("dcm_planner.py_PLANNER")
    assert "/" not in planners.file_stem(DCM) and ":" not in planners.file_stem(DCM)


@pytest.mark.parametrize(
    "spec, says",
    [
        ("nope", "one of ['dmpc'"),
        ("no_such_module_xyz:P", "importing it raised"),
        ("/no/such/dir/p.py:P", "there is no file"),
        ("math:no_such_attr", "has no attribute 'no_such_attr'"),
        ("math:pi", "pi is a float, not a Planner"),
        ("math:", "one of ['dmpc'"),
        (3, "one of ['dmpc'"),
    ],
)
def test_a_bad_planner_names_the_field_the_value_and_what_is_allowed(spec, says):
    with pytest.raises(ConfigError) as e:
        RunConfig(planners=("dmpc", spec))
    assert e.value.field == "run.planners[1]" and e.value.value == spec
    assert says in str(e.value)
    with pytest.raises(ConfigError, match=r"run\.planners"):  # (3: "an array of strings")
        load_config(None, [f"run.planners=['dmpc', {json.dumps(spec)}]"])


def test_register_refuses_builtin_names_specs_and_non_planners(registered):
    p = lmpc_plugin()
    for bad in ("dmpc", "a:b", ""):
        with pytest.raises(ConfigError, match="planner name"):
            planners.register(bad, p)
    with pytest.raises(ConfigError, match="a jaxdmpc.planners.Planner"):
        planners.register("x", lambda: None)
    registered("twice", p)
    planners.register("twice", p)  # the same planner again is fine
    with pytest.raises(ConfigError, match="not registered to another"):
        planners.register("twice", lmpc_plugin())
    with pytest.raises(ConfigError, match=r"Planner\.height"):
        Planner(p.init, p.step, height=1)


# --------------------------------------------------------------------------- reduced model
def test_the_linear_mpc_as_a_plugin_is_the_builtin_bit_for_bit(registered):
    """The plug-in path gives the plug-in exactly what the built-in branch computes from, and
    applies its command as it applies the built-in's: every record is bitwise the built-in
    linear MPC's, but the flags a custom planner fills (flags[0], converged) and the
    iteration count it reports (the counter)."""
    walk = _walk()
    ref = _reduced("linear_mpc", walk)
    got = _reduced(registered("lmpc_plugin", lmpc_plugin()), walk)
    for f in ("c", "z", "a", "cop", "zmp_ref", "nu", "force"):
        np.testing.assert_array_equal(getattr(got, f), getattr(ref, f), f)
    assert got.flags[:, 0].all() and not got.flags[:, 1:].any()
    np.testing.assert_array_equal(got.iterations, np.arange(got.iterations.shape[0]))


def test_a_non_finite_plugin_command_is_flagged_and_kept_out(registered):
    """NaN commands at calls 40-49: flagged there only (nonfinite, not converged), zero jerk
    applied, the carried state rolled back (the counter stops for those calls), everything
    finite; the run before is the clean one."""
    walk = _walk()
    clean = _reduced(registered("clean", lmpc_plugin()), walk)
    rec = _reduced(registered("nan40", lmpc_plugin(40, 50)), walk)
    np.testing.assert_array_equal(np.flatnonzero(rec.flags[:, 2]), np.arange(40, 50))
    assert not rec.flags[40:50, 0].any() and rec.flags[:40, 0].all() and rec.flags[50:, 0].all()
    for x in (rec.c, rec.z, rec.cop, rec.nu):
        assert np.isfinite(x).all()
    np.testing.assert_array_equal(rec.c[:41], clean.c[:41])
    assert not np.array_equal(rec.c[41:], clean.c[41:])  # zero jerk was applied
    # the counter, reported as iterations, holds at 40 through the failed calls
    np.testing.assert_array_equal(rec.iterations[40:51], np.full(11, 40))
    assert rec.iterations[-1] == rec.iterations.shape[0] - 1 - 10


def test_a_mis_shaped_command_is_an_error_naming_the_field(registered):
    def step(ctx, s, inp):
        return s, Command(u=jnp.zeros((3,)))

    name = registered("bad_shape", Planner(lambda ctx, inp: (), step))
    with pytest.raises(ConfigError, match=r"Command\.u = 'shape \(3,\)'"):
        _reduced(name, _walk(8))


def test_a_planner_that_plans_height_and_torso_drives_them():
    """``height=True`` / ``torso=True``: the command's v and w reach the plant (the default
    holds the height by the loop's PD and leaves the torso alone)."""

    def step(ctx, s, inp):
        return s, Command(u=jnp.zeros(2), v=jnp.float32(0.1), w=jnp.full(2, 0.2))

    walk = _walk(8)
    for height, torso in ((False, False), (True, True)):
        name = f"hw_{height}"
        planners.register(name, Planner(lambda ctx, inp: (), step, height=height, torso=torso))
        try:
            rec = _reduced(name, walk)
        finally:
            planners.unregister(name)
        dt = DMPCConfig().dt
        # the jerk integrated from rest: acceleration at step k is k dt jerk
        az = rec.a[:, 2, :]
        if torso:
            np.testing.assert_allclose(az[-1], 0.2 * 7 * dt, rtol=1e-5)
            assert rec.z[-1, 0] > Z_C
        else:
            assert not az.any() and abs(rec.z[-1, 0] - Z_C) < 1e-6


# ------------------------------------------------------------------------- the main job
def test_the_example_dcm_planner_runs_in_the_main_job_beside_the_builtins(tmp_path):
    """experiments/dcm_planner.py, named in run.planners, through the whole main job on the
    reduced model: its metrics in summary.json and the report under its key, its label on
    the figures. Its CoP stays with the reference about as the linear MPC's does (measured
    2026-12-21: critical CoP RMS 28.1 mm against 27.8 mm; 40 mm would be a DCM gain or lag
    gone wrong)."""
    from jaxdmpc import comparison

    cfg = load_config(None, ["run.plant='reduced'", f"run.planners=['linear_mpc', '{DCM}']"])
    comparison.run(cfg, str(tmp_path), progress=False)
    summary = json.load(open(tmp_path / "summary.json"))
    m = summary["metrics"][DCM]
    assert m["finite"] and m["solver_nonfinite_steps"] == 0
    assert m["cop_rms_critical"] < 0.04, m["cop_rms_critical"]
    assert DCM in open(tmp_path / "report.md").read()
    assert (tmp_path / "cop_x.png").exists()
