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
    assert "dcm_planner.py_PLANNER_" in planners.file_stem(DCM)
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


@pytest.mark.parametrize("height, torso", [(False, False), (True, False), (False, True),
                                           (True, True)])  # fmt: skip
def test_a_planner_that_plans_height_or_torso_drives_it(registered, height, torso):
    """``height=True`` / ``torso=True``: the command's v / w reach the plant, each alone;
    otherwise the loop's height PD holds z_ref and the torso is left alone."""

    def step(ctx, s, inp):
        return s, Command(u=jnp.zeros(2), v=jnp.float32(0.1), w=jnp.full(2, 0.2))

    name = registered(f"hw_{height}_{torso}", Planner(lambda c, i: (), step, height, torso))
    rec = _reduced(name, _walk(8))
    dt = DMPCConfig().dt
    # a jerk integrated from rest: the acceleration at step k is k dt jerk
    if torso:
        np.testing.assert_allclose(rec.a[-1, 2], 0.2 * 7 * dt, rtol=1e-5)
    else:
        assert not rec.a.any()
    if height:
        np.testing.assert_allclose(rec.z[-1, 2], 0.1 * 7 * dt, rtol=1e-5)
    else:
        assert abs(rec.z[-1, 0] - Z_C) < 1e-6 and abs(rec.z[-1, 2]) < 1e-6


def test_a_planned_fall_faster_than_gravity_is_counted_as_lost_contact(registered):
    """A planner whose height jerk drives z'' below -g asks the ground to pull: the record
    keeps the unfloored normal force M (z'' + g) (the push is on the CoM, and the measured
    z'' includes it, so it cancels), the CoP and nu stay finite (the floored quotients),
    and rollout_metrics counts exactly the steps at or below metrics.CONTACT_FLOOR."""
    from jaxdmpc import gait, metrics

    jerk = -150.0  # m/s^3: z'' = k dt jerk = -3.75 k m/s^2 (dt 0.025 s), below -g from step 3

    def step(ctx, s, inp):
        return s, Command(u=jnp.zeros(2), v=jnp.float32(jerk))

    walk = _walk(12)
    rec = _reduced(registered("dive", Planner(lambda c, i: (), step, height=True)), walk)
    w, dt = default_weights(jnp.float32), DMPCConfig().dt
    want = float(w.mass) * (rec.z[:, 2] + float(w.gravity)) - rec.force[:, 2]
    np.testing.assert_allclose(rec.normal, want, rtol=1e-6, atol=1e-3)
    lost = rec.normal <= metrics.CONTACT_FLOOR
    np.testing.assert_array_equal(np.flatnonzero(lost), np.arange(3, 12))
    assert np.isfinite(rec.cop).all() and np.isfinite(rec.nu).all()
    ref = gait.sample(gait.WalkPlan(), np.arange(12) * dt)
    m = metrics.rollout_metrics(rec, ref, dt, [], mu_true=0.5)
    assert m["contact_lost_steps"] == 9
    assert (
        metrics.rollout_metrics(_reduced("linear_mpc", walk), ref, dt, [], 0.5)[
            "contact_lost_steps"
        ]
        == 0
    )


def test_a_non_finite_carried_state_is_rolled_back(registered):
    """A state that turns NaN at call 40 (its command finite): that call is flagged and its
    command not applied (zero jerk), the state kept, so the next call is clean again."""
    lm = lmpc_plugin()

    def step(ctx, n, inp):
        n2, cmd = lm.step(ctx, n, inp)
        return jnp.where(inp.k == 40, jnp.nan, n2), cmd

    rec = _reduced(registered("nan_state", Planner(lm.init, step)), _walk())
    np.testing.assert_array_equal(np.flatnonzero(rec.flags[:, 2]), [40])
    np.testing.assert_array_equal(rec.iterations[39:42], [39, 40, 40])
    assert np.isfinite(rec.c).all()


def test_an_unplanned_non_finite_height_or_torso_jerk_is_not_read(registered):
    """v and w are read only where planned: a NaN v or w of a planner with ``height`` and
    ``torso`` False is no failure (the loop's own height and torso are applied)."""
    lm = lmpc_plugin()

    def step(ctx, n, inp):
        n, cmd = lm.step(ctx, n, inp)
        return n, cmd._replace(v=jnp.float32(jnp.nan), w=jnp.full(2, jnp.nan))

    walk = _walk()
    rec = _reduced(registered("nan_vw", Planner(lm.init, step)), walk)
    ref = _reduced(registered("clean_vw", lmpc_plugin()), walk)
    assert not rec.flags[:, 2].any()
    np.testing.assert_array_equal(rec.c, ref.c)


def test_a_plugin_file_with_a_dataclass_and_two_spellings_of_one_file(tmp_path, monkeypatch):
    """A plug-in file using dataclasses under postponed annotations imports (the module is in
    sys.modules while it runs); ``p.py:P`` and ``./p.py:P`` are one planner, refused as a
    repeat; their file names differ from each other's and from a look-alike's."""
    (tmp_path / "p.py").write_text(
        "from __future__ import annotations\n"
        "import dataclasses\n"
        "import jax.numpy as jnp\n"
        "from jaxdmpc.planners import Command, Planner\n"
        "@dataclasses.dataclass(frozen=True)\n"
        "class Gains:\n"
        "    k: float = 1.0\n"
        "G = Gains()\n"
        "P = Planner(lambda c, i: (), lambda c, s, i: (s, Command(u=-G.k * i.c[1])))\n"
    )
    monkeypatch.chdir(tmp_path)
    assert isinstance(planners.get("p.py:P"), Planner)
    assert planners.get("./p.py:P") is planners.get("p.py:P")
    with pytest.raises(ConfigError, match="is the same planner as 'p.py:P'"):
        RunConfig(planners=("p.py:P", "./p.py:P"))
    stems = {planners.file_stem(n) for n in ("a/b.py:P", "a_b.py:P", "a/b.py_P")}
    assert len(stems) == 3 and planners.file_stem("zmp_preview") == "zmp_preview"


# ------------------------------------------------------------------------- the main job
def test_the_example_dcm_planner_runs_in_the_main_job_beside_the_builtins(tmp_path):
    """experiments/dcm_planner.py, named in run.planners, through the whole main job on the
    reduced model: its metrics in summary.json and the report under its key, its label on
    the figures (plotting.planner_label). Its CoP stays with the reference about as the
    linear MPC's does (measured 2026-12-21: critical CoP RMS 28.1 mm against 27.8 mm; 40 mm
    would be a DCM gain or lag gone wrong)."""
    from jaxdmpc import comparison

    cfg = load_config(None, ["run.plant='reduced'", f"run.planners=['linear_mpc', '{DCM}']"])
    comparison.run(cfg, str(tmp_path), progress=False)
    from jaxdmpc.plotting import planner_label

    assert planner_label(DCM) == "DCM tracking (example plug-in)"
    summary = json.load(open(tmp_path / "summary.json"))
    m = summary["metrics"][DCM]
    assert m["finite"] and m["solver_nonfinite_steps"] == 0
    assert m["cop_rms_critical"] < 0.04, m["cop_rms_critical"]
    assert DCM in open(tmp_path / "report.md").read()
    assert (tmp_path / "cop_x.png").exists()
