"""The reduced-model rollout (jaxdmpc.reduced_sim): a non-finite command is flagged, and kept
out of the plant, for the baselines as for the DMPC (whose solve falls back on its own)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdmpc import reduced_sim
from jaxdmpc.baselines import constrained_mpc, zmp_preview
from jaxdmpc.errors import ConfigError, StateError
from jaxdmpc.problem import DMPCConfig, default_weights

Z_C = 0.53  # m, the iCub's CoM height (configs/default.toml)
T, BAD = 12, 5  # steps run; the step that first previews a NaN reference


@pytest.mark.parametrize("planner", ["zmp_preview", "linear_mpc", "constrained_mpc"])
def test_nonfinite_baseline_command_is_flagged_and_kept_out(planner):
    cfg = DMPCConfig()
    N = cfg.n_preview
    zmp_ref = np.zeros((T + N + 1, 2), np.float32)
    zmp_ref[:, 1] = 0.02
    P = 20 if planner == "zmp_preview" else N  # the planner's preview length
    bad = zmp_ref.copy()
    # first previewed at step BAD: the windows are rows k + 1 ... k + P (zmp_preview's also
    # row k: P + 1 rows, gait.preview_window(include_current=True))
    bad[P + BAD] = np.nan
    gains = zmp_preview.design(cfg.dt, Z_C, P, 1.0, 1e-6) if planner == "zmp_preview" else None

    # double support, feet 0.136 m apart (constrained_mpc)
    seg = (jnp.tile(jnp.asarray([[0.0, 0.068]]), (T + N + 1, 1)),
           jnp.tile(jnp.asarray([[0.0, -0.136]]), (T + N + 1, 1)))  # fmt: skip

    def go(ref):
        rec = reduced_sim.rollout(
            planner, cfg, default_weights(jnp.float32), jnp.asarray(ref),
            jnp.zeros((T, 3), jnp.float32), jnp.zeros((3, 2), jnp.float32), Z_C, gains,
            support=seg, cmpc=constrained_mpc.ConstrainedMPCConfig(),
        )  # fmt: skip
        return jax.tree.map(np.asarray, rec)

    clean, rec = go(zmp_ref), go(bad)
    assert not clean.flags[:, 2].any()
    hit = rec.flags[:, 2]
    first = int(np.argmax(hit))
    assert hit.any() and first == BAD, hit  # flagged where the NaN is first previewed
    for x in (rec.c, rec.z, rec.cop, rec.nu):  # nothing non-finite reached the plant
        assert np.isfinite(x).all()
    # until then, the run is the clean one
    np.testing.assert_array_equal(rec.c[: first + 1], clean.c[: first + 1])


@pytest.mark.parametrize("planner", ["zmp_preview", "linear_mpc", "constrained_mpc"])
def test_a_planner_recovers_once_the_nan_has_left_its_preview(planner):
    """The NaN row of the test above, a run long enough for it to leave the preview window:
    flagged while previewed, then clean again; the constrained MPC's ADMM state carried
    through the NaN steps is the last finite one (a NaN there would never leave: measured by
    removing the rollback, flags to the end of the run), so it converges again."""
    cfg = DMPCConfig()
    N = cfg.n_preview
    T_long = BAD + N + 25
    zmp_ref = np.zeros((T_long + N + 1, 2), np.float32)
    zmp_ref[:, 1] = 0.02
    zmp_ref[N + BAD] = np.nan
    seg = (jnp.tile(jnp.asarray([[0.0, 0.068]]), (T_long + N + 1, 1)),
           jnp.tile(jnp.asarray([[0.0, -0.136]]), (T_long + N + 1, 1)))  # fmt: skip
    # ZMP preview's window is the current sample (its integral error reads it) and P = 20
    # previewed ones, and it carries the integral: the rollback must keep a NaN out of it
    P = 20 if planner == "zmp_preview" else N
    gains = zmp_preview.design(cfg.dt, Z_C, P, 1.0, 1e-6) if planner == "zmp_preview" else None
    rec = jax.tree.map(np.asarray, reduced_sim.rollout(
        planner, cfg, default_weights(jnp.float32), jnp.asarray(zmp_ref),
        jnp.zeros((T_long, 3), jnp.float32), jnp.zeros((3, 2), jnp.float32), Z_C, gains,
        support=seg, cmpc=constrained_mpc.ConstrainedMPCConfig(),
    ))  # fmt: skip
    hit = np.flatnonzero(rec.flags[:, 2])
    # previewed from the step whose window first holds row N + BAD until the last that does
    # (the MPCs' windows are rows k+1..k+N, ZMP preview's k..k+P)
    first = N + BAD - P
    last = N + BAD if planner == "zmp_preview" else N + BAD - 1
    np.testing.assert_array_equal(hit, np.arange(first, last + 1))
    assert np.isfinite(rec.c).all()
    if planner == "constrained_mpc":
        conv = rec.flags[:, 0]
        assert conv[:BAD].all() and conv[BAD + N :].all() and not conv[BAD : BAD + N].any()


def test_bad_inputs_name_the_argument_before_tracing():
    """A reference shorter than T + n_preview rows would be read clamped (its last row) and a
    planner's missing parameters would fail deep in the trace: both are refused up front."""
    cfg = DMPCConfig()
    N, w = cfg.n_preview, default_weights(jnp.float32)
    forces, c0 = jnp.zeros((T, 3), jnp.float32), jnp.zeros((3, 2), jnp.float32)
    ok = jnp.zeros((T + N, 2), jnp.float32)
    with pytest.raises(StateError, match=rf"reduced_sim.zmp_ref = \({T + N - 1}, 2\)") as info:
        reduced_sim.rollout("linear_mpc", cfg, w, ok[1:], forces, c0, Z_C)
    assert f"({T + N}, 2) or longer" in info.value.allowed
    with pytest.raises(StateError, match="reduced_sim.forces"):
        reduced_sim.rollout("linear_mpc", cfg, w, ok, forces[:, :2], c0, Z_C)
    with pytest.raises(StateError, match="reduced_sim.support.d"):
        reduced_sim.rollout("constrained_mpc", cfg, w, ok, forces, c0, Z_C, support=(ok, ok[2:]),
                            cmpc=constrained_mpc.ConstrainedMPCConfig())  # fmt: skip
    with pytest.raises(ConfigError, match="reduced_sim.zmp_gains"):
        reduced_sim.rollout("zmp_preview", cfg, w, ok, forces, c0, Z_C)
    with pytest.raises(ConfigError, match="reduced_sim.cmpc"):
        reduced_sim.rollout("constrained_mpc", cfg, w, ok, forces, c0, Z_C, support=(ok, ok))
    # the preview gains must be the loop's: its period, CoM height and gravity (gains of 10
    # ms on this 25 ms loop made a walk diverge to 1e20 mm, every value finite) ...
    for kw, name in (({"dt": 0.01}, "dt"), ({"z_c": 0.8}, "z_c"), ({"g": 1.62}, "g")):
        a = {"dt": cfg.dt, "z_c": Z_C, "g": 9.81} | kw
        gains = zmp_preview.design(a["dt"], a["z_c"], 20, g=a["g"])
        with pytest.raises(ConfigError) as info:
            reduced_sim.rollout("zmp_preview", cfg, w, ok, forces, c0, Z_C, gains)
        assert info.value.field == f"reduced_sim.zmp_gains.{name}"
    # ... and its window, rows k .. k + n_preview, inside the reference
    long = zmp_preview.design(cfg.dt, Z_C, N + 5)
    with pytest.raises(StateError, match=rf"\({T + N + 5}, 2\) or longer"):
        reduced_sim.rollout("zmp_preview", cfg, w, ok, forces, c0, Z_C, long)
    ref = jnp.zeros((T + N + 5, 2), jnp.float32)
    assert reduced_sim.rollout("zmp_preview", cfg, w, ref, forces, c0, Z_C, long).cop.shape == (
        T, 2,
    )  # fmt: skip
    # the shortest accepted reference runs
    assert reduced_sim.rollout("linear_mpc", cfg, w, ok, forces, c0, Z_C).cop.shape == (T, 2)
