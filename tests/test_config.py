"""TOML configuration layer of jaxdmpc.config: defaults, merging, overrides, errors, dumps."""

from __future__ import annotations

import dataclasses
import pathlib
import tomllib
import typing

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxdmpc import config as C
from jaxdmpc.errors import ConfigError, StateError
from jaxdmpc.gait import WalkPlan
from jaxdmpc.problem import (
    INT_BOUNDS,
    WEIGHT_RULES,
    DMPCConfig,
    Weights,
    default_weights,
    make_problem,
    validate_problem,
)

REPO = pathlib.Path(__file__).resolve().parents[1]
TOP_DEFAULT = REPO / "configs" / "default.toml"
PAPER = REPO / "configs" / "paper_horizons.toml"


def _write(tmp_path: pathlib.Path, text: str) -> pathlib.Path:
    path = tmp_path / "cfg.toml"
    path.write_text(text)
    return path


def _raises(field: str, *, text: str | None = None, overrides=()) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        C.loads_config(text, overrides)
    assert info.value.field == field, str(info.value)
    assert field in str(info.value)
    return info.value


# --- defaults ------------------------------------------------------------------------------


def test_default_equals_dataclass_defaults():
    cfg = C.load_config()
    assert cfg == C.Config()
    assert cfg.dmpc == DMPCConfig()
    assert cfg.walk == WalkPlan()
    assert cfg.scenario.pushes == (
        C.Push(t=2.0, duration=0.1, force=(0.0, 40.0, 0.0)),
        C.Push(t=3.0, duration=0.1, force=(40.0, 0.0, 0.0)),
    )
    assert cfg.run.planners == ("dmpc", "zmp_preview", "linear_mpc")


def test_default_file_spells_out_every_key():
    raw = tomllib.loads(C.default_toml())
    assert raw == C.config_to_dict(C.Config())
    for section, table in raw.items():
        for key, value in table.items():
            if key != "pushes":  # an array of tables; its keys are checked by the equality
                expected = type(C.config_to_dict(C.Config())[section][key])
                assert type(value) is expected, f"{section}.{key}: write {expected.__name__}"


def test_default_file_has_a_comment_per_key():
    for line in C.default_toml().splitlines():
        s = line.strip()
        if s and not s.startswith(("#", "[")):
            assert "#" in s, f"no comment (units) on: {line!r}"


def test_top_level_default_is_the_embedded_file():
    # one file, not two copies kept equal by hand (a stale copy once fed a run old values)
    assert TOP_DEFAULT.is_symlink()
    assert TOP_DEFAULT.resolve() == (REPO / "jaxdmpc" / "configs" / "default.toml").resolve()
    assert TOP_DEFAULT.read_text() == C.default_toml()
    assert C.load_config(TOP_DEFAULT) == C.load_config()


def test_weights_config_matches_default_weights():
    got = C.WeightsConfig().to_weights(jnp.float32)
    want = default_weights(jnp.float32)
    for name, a, b in zip(want._fields, got, want, strict=True):
        assert a.dtype == b.dtype == jnp.float32, name
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)


def test_paper_horizons_file():
    cfg = C.load_config(PAPER)
    d = cfg.dmpc
    assert (d.dt, d.n_preview, d.n_b, d.n_s, d.n_t) == (0.025, 40, 40, 10, 10)
    assert d.n_b * d.dt == pytest.approx(1.0) and d.n_s * d.dt == pytest.approx(0.25)
    assert cfg.weights == C.WeightsConfig() and cfg.scenario == C.ScenarioConfig()


# --- merging and overrides -----------------------------------------------------------------


def test_partial_file_merges_over_default(tmp_path):
    path = _write(tmp_path, "[dmpc]\nn_s = 12\n\n[scenario]\nmu = 0.3\n")
    cfg = C.load_config(path)
    assert cfg.dmpc == dataclasses.replace(DMPCConfig(), n_s=12)
    assert cfg.scenario == dataclasses.replace(C.ScenarioConfig(), mu=0.3)
    assert cfg.weights == C.WeightsConfig() and cfg.run == C.RunConfig()


def test_file_pushes_replace_the_list(tmp_path):
    text = "[[scenario.pushes]]\nt = 1\nduration = 0.2\nforce = [0, -30, 0]\n"
    cfg = C.load_config(_write(tmp_path, text))
    assert cfg.scenario.pushes == (C.Push(1.0, 0.2, (0.0, -30.0, 0.0)),)
    assert isinstance(cfg.scenario.pushes[0].t, float)
    assert C.loads_config("[scenario]\npushes = []\n").scenario.pushes == ()


def test_overrides_with_types(tmp_path):
    cfg = C.load_config(
        _write(tmp_path, "[dmpc]\nn_s = 20\n"),
        [
            "dmpc.n_s=12",
            "scenario.mu=0.3",
            'run.planners=["dmpc"]',
            "weights.Omega_z=[1,1,0.1]",
            "dmpc.scheme=dual",
            "dmpc.admm_adaptive=true",
            "wbc.solver=qpax",
            "weights.mass = 30",
            "scenario.pushes=[{t=0.5, duration=0.05, force=[1, 2, 3]}]",
        ],
    )
    assert cfg.dmpc.n_s == 12  # the override wins over the file
    assert cfg.scenario.mu == 0.3
    assert cfg.run.planners == ("dmpc",)
    assert cfg.weights.Omega_z == (1.0, 1.0, 0.1)
    assert all(isinstance(v, float) for v in cfg.weights.Omega_z)
    assert cfg.dmpc.scheme == "dual" and cfg.dmpc.admm_adaptive is True
    assert cfg.wbc.solver == "qpax"
    assert cfg.weights.mass == 30.0 and isinstance(cfg.weights.mass, float)
    assert cfg.scenario.pushes == (C.Push(0.5, 0.05, (1.0, 2.0, 3.0)),)


def test_later_override_wins():
    assert C.loads_config(None, ["dmpc.n_s=12", "dmpc.n_s=11"]).dmpc.n_s == 11


@pytest.mark.parametrize("bad", ["dmpc.n_s", "n_s=3", "dmpc.n_s.x=3", ".n_s=3", "dmpc.=3"])
def test_malformed_override(bad):
    err = _raises("--set", overrides=[bad])
    assert err.value == bad


# --- errors --------------------------------------------------------------------------------


def test_unknown_section():
    err = _raises("dmcp", text="[dmcp]\nn_s = 3\n")
    for name in ("dmpc", "weights", "walk", "zmp_preview", "scenario", "run"):
        assert name in err.allowed
    _raises("foo", overrides=["foo.bar=1"])


def test_unknown_key():
    err = _raises("dmpc.n_z", overrides=["dmpc.n_z=3"])
    assert "one of" in err.allowed and "'n_s'" in err.allowed and "'n_preview'" in err.allowed
    assert "dmpc.n_z" in str(err) and "'n_t'" in str(err)
    err = _raises("scenario.pushes[0].magnitude", text=(
        "[[scenario.pushes]]\nt = 1.0\nduration = 0.1\nforce = [0, 1, 0]\nmagnitude = 3\n"
    ))  # fmt: skip
    assert "'force'" in err.allowed


@pytest.mark.parametrize(
    "override, field",
    [
        ('dmpc.n_s="10"', "dmpc.n_s"),  # a string for an int
        ("dmpc.n_s=10.0", "dmpc.n_s"),  # a float for an int
        ("dmpc.max_iter=true", "dmpc.max_iter"),  # bool is not an int
        ("dmpc.dt=true", "dmpc.dt"),  # ... nor a float
        ("dmpc.dt=fast", "dmpc.dt"),  # a bare word is a string
        ("dmpc.dt=nan", "dmpc.dt"),  # floats must be finite
        ("dmpc.admm_adaptive=1", "dmpc.admm_adaptive"),
        ("dmpc.scheme=3", "dmpc.scheme"),
        ("dmpc.scheme=newton", "dmpc.scheme"),
        ("wbc.solver=3", "wbc.solver"),
        ("wbc.dmpc_height_pd=1", "wbc.dmpc_height_pd"),  # an int is not a boolean
        ("weights.Omega_z=[1, 1]", "weights.Omega_z"),
        ('weights.Omega_z=[1, "a", 0]', "weights.Omega_z"),
        ("weights.Omega_z=1.0", "weights.Omega_z"),
        ("run.planners=dmpc", "run.planners"),  # a string, not an array of strings
        ("run.seed=1.5", "run.seed"),
        ("scenario.pushes=3", "scenario.pushes"),
        ("scenario.pushes=[3]", "scenario.pushes[0]"),
        ("scenario.pushes=[{t=1, duration=0.1}]", "scenario.pushes[0].force"),
    ],
)
def test_wrong_type(override, field):
    _raises(field, overrides=[override])


def test_wrong_type_message_names_expected_type():
    err = _raises("dmpc.n_s", overrides=['dmpc.n_s="10"'])
    assert err.value == "10" and "integer" in err.allowed
    err = _raises("dmpc.dt", overrides=["dmpc.dt=true"])
    assert "float" in err.allowed


def test_section_must_be_a_table():
    _raises("dmpc", text="dmpc = 3\n")


_PUSH = "{t=0, duration=1, force=[0, 1, 0]}"


@pytest.mark.parametrize(
    "overrides, field",
    [
        (["dmpc.n_s=50"], "dmpc.n_s"),  # n_s > n_preview = 40
        (["dmpc.dt=0"], "dmpc.dt"),
        (["dmpc.dt=-0.01"], "dmpc.dt"),
        (["dmpc.n_b=30"], "dmpc.n_preview"),  # N != max(n_b, n_s)
        (["weights.mu=0"], "weights.mu"),
        (["weights.mu=-0.5"], "weights.mu"),
        (["weights.omega_s=-1"], "weights.omega_s"),
        (["weights.inertia=[0.6, -0.1]"], "weights.inertia"),
        (["scenario.mu=0"], "scenario.mu"),
        (["scenario.com_height=0"], "scenario.com_height"),
        (["scenario.duration=-1"], "scenario.duration"),
        (["scenario.push_amplitude=-1"], "scenario.push_amplitude"),
        (["zmp_preview.preview=0"], "zmp_preview.preview"),
        (["zmp_preview.preview=0.01"], "zmp_preview.preview"),  # < dmpc.dt: no sample
        (["zmp_preview.r=0"], "zmp_preview.r"),
        (["walk.double_support_ratio=1"], "walk.double_support_ratio"),
        (["walk.n_steps=-1"], "walk.n_steps"),
        (['run.planners=["dmpc", "mpc"]'], "run.planners[1]"),
        (["run.planners=[]"], "run.planners"),
        (['run.planners=["dmpc", "dmpc"]'], "run.planners"),
        (["run.seed=-1"], "run.seed"),
        (["wbc.solver=bogus"], "wbc.solver"),
        (['sim.planner_state="estimated"'], "sim.planner_state"),
        (['wbc.solver="QPAX"'], "wbc.solver"),
        (["scenario.pushes=[{t=1, duration=0, force=[0, 1, 0]}]"], "scenario.pushes[0].duration"),
        ([f"scenario.pushes=[{_PUSH}, {_PUSH.replace('t=0', 't=-1')}]"], "scenario.pushes[1].t"),
        # a push after the run's end (6.8 s, the walk's) would never act
        (["scenario.pushes=[{t=100, duration=0.1, force=[0, 1, 0]}]"], "scenario.pushes[0].t"),
        (["scenario.duration=2.5"], "scenario.pushes[1].t"),  # the default's second, at 3 s
        (['sim.robot="iCubNowhere"'], "sim.robot"),
        (["dmpc.kernel=cuda"], "dmpc.kernel"),
        (["dmpc.kernel=fused", "dmpc.scheme=dual"], "dmpc.scheme"),  # not in the fused kernel
        (["dmpc.kernel=fused", "dmpc.line_search=parallel"], "dmpc.line_search"),
        (["dmpc.metric_first_blocks=[-1]"], "dmpc.metric_first_blocks"),
        (["dmpc.metric_first_blocks=[3, 0]"], "dmpc.metric_first_blocks"),
        (["dmpc.metric_first_blocks=[100001]"], "dmpc.metric_first_blocks"),
        (["dmpc.metric_first_blocks=[true]"], "dmpc.metric_first_blocks"),
        (["dmpc.metric_first_blocks=3"], "dmpc.metric_first_blocks"),  # a list, not a number
        (["dmpc.metric_first_blocks=[1, 1, 1, 1, 1, 1, 1, 1, 1]"], "dmpc.metric_first_blocks"),
    ],
)
def test_out_of_range(overrides, field):
    _raises(field, overrides=overrides)


@pytest.mark.parametrize(
    "override, field",
    [
        ("dmpc.max_iter=3000000000", "dmpc.max_iter"),  # once an OverflowError in jit
        ("dmpc.max_iter=100001", "dmpc.max_iter"),
        ("dmpc.ls_max=1001", "dmpc.ls_max"),
        ("dmpc.metric_period=100001", "dmpc.metric_period"),
        ("dmpc.n_preview=10001", "dmpc.n_preview"),
        ("dmpc.n_s=3000000000", "dmpc.n_s"),  # the bound, before "<= n_preview"
        ("dmpc.n_t=10001", "dmpc.n_t"),
    ],
)
def test_integer_settings_are_bounded(override, field):
    err = _raises(field, overrides=[override])
    assert err.value == int(override.split("=")[1])
    assert f"[1, {INT_BOUNDS[field.split('.')[1]]}]" in err.allowed


def test_integer_settings_at_their_bounds_load():
    cfg = C.loads_config(None, ["dmpc.max_iter=100000", "dmpc.metric_period=100000"])
    assert (cfg.dmpc.max_iter, cfg.dmpc.metric_period) == (100000, 100000)
    d = DMPCConfig(n_preview=10000, n_b=10000, n_s=10000, n_t=10000, ls_max=1000)
    assert d.n_couple == 10000
    assert max(INT_BOUNDS.values()) < 2**31  # int32 in the compiled program


def test_push_after_the_end_is_allowed_when_pushes_are_off():
    cfg = C.load_config(None, ["scenario.duration=2.5", "scenario.push_amplitude=0"])
    assert cfg.scenario.pushes[1].t == 3.0


def test_run_plant_is_checked_on_direct_construction():
    with pytest.raises(ConfigError) as info:
        C.RunConfig(plant="foo")
    assert info.value.field == "run.plant" and "reduced" in info.value.allowed


def test_bad_planner_lists_choices():
    err = _raises("run.planners[0]", overrides=['run.planners=["mpc"]'])
    for name in C.PLANNERS:
        assert name in err.allowed


def test_bad_file(tmp_path):
    path = _write(tmp_path, "[dmpc\nn_s = 3\n")
    with pytest.raises(ConfigError) as info:
        C.load_config(path)
    assert info.value.field == str(path)
    with pytest.raises(ConfigError):
        C.load_config(tmp_path / "missing.toml")


def test_direct_construction_validates():
    with pytest.raises(ConfigError, match="push.duration"):
        C.Push(t=0.0, duration=0.0, force=(0.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="weights.rho"):
        C.WeightsConfig(rho=0.0)
    with pytest.raises(ConfigError, match="scenario.pushes"):
        C.ScenarioConfig(pushes=((1.0, 0.1, (0.0, 0.0, 0.0)),))
    with pytest.raises(ConfigError, match="walk"):
        C.Config(walk=DMPCConfig())


def _real_fields():
    """(section, field) of every float setting of every section, read from the type hints."""
    for sec in dataclasses.fields(C.Config):
        cls = typing.get_type_hints(C.Config)[sec.name]
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if hints[f.name] is float:
                yield sec.name, f.name


REAL_FIELDS = list(_real_fields())


def test_real_fields_found():
    # the walk of the type hints finds the sections' float settings (not an empty grid)
    got = set(REAL_FIELDS)
    for want in [
        ("dmpc", "dt"),
        ("sim", "physics_dt"),
        ("wbc", "admm_rho"),
        ("walk", "step_length"),
    ]:
        assert want in got
    assert len(REAL_FIELDS) > 40


@pytest.mark.parametrize("bad", [True, "0.1", None, float("nan"), float("inf")])
@pytest.mark.parametrize(("section", "name"), REAL_FIELDS)
def test_direct_construction_rejects_non_reals(section, name, bad):
    # the dataclasses are public API (jd.DMPCConfig(dt=...)): a bool, a string, None or a
    # non-finite number gives the ConfigError naming the field, never a TypeError or a pass
    default = getattr(C.Config(), section)
    with pytest.raises(ConfigError) as info:
        dataclasses.replace(default, **{name: bad})
    assert info.value.field == f"{section}.{name}", str(info.value)


def test_helpers():
    cfg = C.Config()
    assert cfg.zmp_preview.n_preview(cfg.dmpc.dt) == 40
    assert cfg.scenario.resolved_duration(cfg.walk) == cfg.walk.duration
    assert dataclasses.replace(cfg.scenario, duration=2.5).resolved_duration(cfg.walk) == 2.5


# --- dump, round trip, hash ----------------------------------------------------------------


def test_dump_round_trip_default_and_edited():
    for cfg in (
        C.Config(),
        C.loads_config(None, ["dmpc.scheme=dual", "scenario.pushes=[]", 'run.planners=["dmpc"]']),
        C.load_config(PAPER, ["weights.omega_u=1.2345678901234567e-7", "walk.step_length=-0.02"]),
    ):
        text = C.dump_toml(cfg)
        assert C.loads_config(text) == cfg
        assert C.config_from_dict(tomllib.loads(text)) == cfg
        assert C.dump_toml(C.loads_config(text)) == text


def test_dump_escapes_strings():
    assert tomllib.loads("v = " + C._toml_value('a"b\\c\n\u00e9'))["v"] == 'a"b\\c\n\u00e9'


_pos = st.floats(min_value=1e-6, max_value=1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None)
@given(
    mass=_pos,
    mu=_pos,
    omega_z=st.tuples(_pos, _pos, st.floats(0.0, 1e3)),
    step_length=st.floats(-1.0, 1.0),
    n_steps=st.integers(0, 30),
    force=st.tuples(*[st.floats(-1e4, 1e4)] * 3),
    seed=st.integers(0, 2**31 - 1),
)
def test_round_trip_hypothesis(mass, mu, omega_z, step_length, n_steps, force, seed):
    base = C.Config()
    cfg = dataclasses.replace(
        base,
        weights=dataclasses.replace(base.weights, mass=mass, mu=mu, Omega_z=omega_z),
        walk=dataclasses.replace(base.walk, step_length=step_length, n_steps=n_steps),
        scenario=dataclasses.replace(base.scenario, mu=mu, pushes=(C.Push(0.5, 0.1, force),)),
        run=dataclasses.replace(base.run, seed=seed),
    )
    back = C.loads_config(C.dump_toml(cfg))
    assert back == cfg
    assert C.config_hash(back) == C.config_hash(cfg)


def test_config_hash():
    h = C.config_hash(C.Config())
    assert len(h) == 16 and int(h, 16) >= 0
    assert C.config_hash(C.load_config()) == h  # equal configs, equal hashes
    assert C.config_hash(C.load_config(TOP_DEFAULT)) == h
    for override in (
        "dmpc.n_s=11",
        "scenario.mu=0.3000001",
        "run.seed=1",
        "dmpc.scheme=dual",
        "wbc.solver=qpax",
    ):
        assert C.config_hash(C.loads_config(None, [override])) != h, override


# --- weights and problem inputs (jaxdmpc.problem) ------------------------------------------


def test_weight_rules_cover_every_weight():
    fields = [f.name for f in dataclasses.fields(C.WeightsConfig)]
    assert list(WEIGHT_RULES) == list(Weights._fields) == fields


@pytest.mark.parametrize(
    "field, value",
    [
        ("mass", -1.0),
        ("mu", float("nan")),
        ("mu", 0.0),
        ("rho", float("inf")),
        ("mass", 1e39),  # not finite in float32
        ("omega_s", -1.0),
        ("inertia", (0.6, -0.1)),
        ("Omega_z", (1.0, 2.0)),  # once passed, then failed deep in dd.solve_jit
        ("Omega_w", 1.0),
        ("mu", (0.5, 0.5)),
    ],
)
@pytest.mark.filterwarnings("ignore:overflow encountered in cast")
def test_default_weights_checks_shape_and_range(field, value):
    with pytest.raises(ConfigError) as info:
        default_weights(**{field: value})
    assert info.value.field == f"weights.{field}", str(info.value)
    assert f"shape {WEIGHT_RULES[field][0]}" in info.value.allowed


def test_default_weights_and_weights_config_share_their_rules():
    # at each lower bound: accepted by both where the bound is not strict, by neither where
    # it is; below it by neither
    for name, (shape, low, strict) in WEIGHT_RULES.items():
        for value, ok in ((low, not strict), (low - 1.0, False)):
            v = value if shape == () else (value,) * shape[0]
            for build in (default_weights, C.WeightsConfig):
                if ok:
                    build(**{name: v})
                else:
                    with pytest.raises(ConfigError, match=f"weights.{name}"):
                        build(**{name: v})


def test_default_weights_traced_overrides():
    mus = jnp.asarray([0.3, 0.5, 0.8])
    got = jax.vmap(lambda m: default_weights(mu=m).mu)(mus)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(mus))
    assert float(jax.jit(lambda m: default_weights(mass=m).mass)(30.0)) == 30.0
    with pytest.raises(ConfigError, match="weights.Omega_z"):  # shapes are checked traced too
        jax.vmap(lambda m: default_weights(Omega_z=jnp.stack([m, m])))(mus)


CFG = DMPCConfig()
C0 = [[0.0, 0.0], [0.1, 0.05], [0.0, 0.0]]
Z0 = [0.53, 0.0, 0.0]


def _problem(**kw):
    args = dict(c0=C0, z0=Z0, zmp_ref=np.zeros((CFG.n_preview, 2)))
    args.update(kw)
    return make_problem(CFG, args.pop("c0"), args.pop("z0"), args.pop("zmp_ref"), **args)


@pytest.mark.parametrize(
    "kwargs, field, allowed",
    [
        # (x, y) by (pos, vel, acc): once reshaped row-major into another state
        (dict(c0=np.arange(6.0).reshape(2, 3)), "problem.c0", "shape (3, 2): rows pos/vel/acc"),
        (dict(c0=[0.0, 0.0]), "problem.c0", "shape (3, 2)"),  # once a bare reshape TypeError
        (dict(c0=np.zeros(6)), "problem.c0", "shape (3, 2)"),  # flat: which layout?
        (dict(z0=[0.53, 0.0]), "problem.z0", "shape (3,)"),
        (dict(a0=np.zeros((2, 3))), "problem.a0", "shape (3, 2)"),
        # once a bare broadcasting ValueError
        (dict(zmp_ref=np.zeros((41, 2))), "problem.zmp_ref", "shape (40, 2)"),
        (dict(zmp_ref=np.zeros((40, 3))), "problem.zmp_ref", "or (2,)"),
        (dict(z_ref=np.zeros((40, 2))), "problem.z_ref", "shape (40, 3)"),
        (dict(a_ref=np.zeros((40, 2, 3))), "problem.a_ref", "shape (40, 3, 2)"),
    ],
)
def test_make_problem_checks_shapes(kwargs, field, allowed):
    with pytest.raises(StateError) as info:
        _problem(**kwargs)
    assert info.value.field == field, str(info.value)
    assert allowed in info.value.allowed
    bad = next(iter(kwargs.values()))
    assert str(np.shape(bad)) in str(info.value)


def test_make_problem_checks_weights():
    w = default_weights()._replace(Omega_z=jnp.ones(2))
    with pytest.raises(ConfigError, match="weights.Omega_z"):
        _problem(weights=w)
    with pytest.raises(ConfigError, match="weights"):
        _problem(weights=dict(default_weights()._asdict()))


def test_make_problem_documented_forms():
    N = CFG.n_preview
    p = _problem(zmp_ref=[0.01, 0.02], z_ref=[0.5, 0.0, 0.0], a_ref=np.full((3, 2), 0.1))
    assert p.zmp_ref.shape == (N, 2) and p.z_ref.shape == (N, 3) and p.a_ref.shape == (N, 3, 2)
    np.testing.assert_array_equal(np.asarray(p.zmp_ref), np.tile(np.float32([0.01, 0.02]), (N, 1)))
    np.testing.assert_array_equal(np.asarray(p.c0), np.asarray(C0, np.float32))
    q = _problem(zmp_ref=np.zeros((N, 2)), z_ref=np.zeros((N, 3)), a_ref=np.zeros((N, 3, 2)))
    validate_problem(CFG, p)
    validate_problem(CFG, q)
    # traced: shapes are per instance under vmap
    got = jax.vmap(lambda c: _problem(c0=c).c0)(jnp.zeros((4, 3, 2)))
    assert got.shape == (4, 3, 2)


@pytest.mark.parametrize(
    "field, value",
    [("Omega_z", jnp.ones(2)), ("mu", jnp.ones(2)), ("inertia", jnp.ones((2, 1)))],
)
def test_validate_problem_checks_weight_shapes(field, value):
    p = _problem()
    p = p._replace(weights=p.weights._replace(**{field: value}))
    with pytest.raises(ConfigError) as info:
        validate_problem(CFG, p)
    assert info.value.field == f"weights.{field}", str(info.value)
    assert str(tuple(value.shape)) in str(info.value) and "shape" in info.value.allowed


def test_validate_problem_traced():
    p = _problem()
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), p)
    jax.vmap(lambda q: validate_problem(CFG, q))(batch)  # shapes checked, values skipped
    jax.jit(lambda q: validate_problem(CFG, q))(p)
    bad = batch._replace(weights=batch.weights._replace(Omega_z=jnp.ones((2, 2))))
    with pytest.raises(ConfigError, match="weights.Omega_z"):
        jax.vmap(lambda q: validate_problem(CFG, q))(bad)
    nan = p._replace(weights=p.weights._replace(mu=jnp.float32(jnp.nan)))
    with pytest.raises(ConfigError, match="weights.mu"):
        validate_problem(CFG, nan)
