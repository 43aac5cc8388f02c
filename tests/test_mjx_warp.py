"""MJX's Warp implementation of the iCub's physics (jaxdmpc.sim.warp_physics) against MuJoCo C.

Warp runs here on its CPU backend (slow: ~15 ms a step for two worlds on 2 cores; its kernels
take ~1 min to build on a cold cache), so one function is compiled: a 200-step PD-held rollout
(test_icub_model.py's gains: without control the robot collapses, a chaotic fall in which the
JAX implementation drifts from C as far as Warp does, 5e-4 rad by step 50) vmapped over two
environments started at different poses, each compared with its own MuJoCo C rollout. The
benchmark's warp rows (``jaxdmpc bench rollout --physics-impls warp``) run the same
:func:`warp_physics.rollout` with the controls held.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxdmpc.errors import ConfigError
from jaxdmpc.sim import icub, warp_physics

needs_warp = pytest.mark.skipif(
    not warp_physics.available(), reason=f"needs {warp_physics.WARP_REQUIREMENT}"
)

N_STEPS = 200  # 0.4 s at 2 ms, as test_icub_model.py's MJX-vs-C test
KP, KD = 300.0, 2.0  # test_icub_model.py's PD gains (why these: there)
# Warp (float32) against MuJoCo C (float64), same model, options and PD law, 200 steps:
# measured max |dqpos| 1.6e-7 and 2.7e-7 rad (2-core CPU, 2026-12-16; the JAX
# implementation's test measures 1.0e-5 on its batched step). 1e-5 is a ~40x margin; a
# modelling difference (an option the Warp port reads otherwise) shows within a few steps
# at > 1e-3.
WARP_QPOS_ATOL = 1e-5
# The second environment starts 1 cm forward and 2 cm higher (it drops onto the floor): its
# trajectory must differ from the first's by far more than the tolerance, so a batch rule that
# mixed the worlds up would fail.
OFFSET = np.array([0.01, 0.0, 0.02])
# Warp against the JAX implementation: Warp is within 3e-7 of C (above), so their difference
# is the JAX implementation's own error against C, which test_icub_model.py bounds by 1e-4
# (MJX_QPOS_ATOL; measured 1e-5 at 200 steps). Measured here: 5.8e-6 after 10 steps.
JAX_WARP_QPOS_ATOL = 1e-4


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return icub.build_icub()


def _pd(qref):
    return lambda qpos, qvel: KP * (qref - qpos[7:]) - KD * qvel[6:]


def _c_rollout(model, qpos0, qref, n):
    d = mujoco.MjData(model)
    d.qpos[:] = qpos0
    mujoco.mj_forward(model, d)
    for _ in range(n):
        d.ctrl[:] = _pd(qref)(d.qpos, d.qvel)
        mujoco.mj_step(model, d)
    return d.qpos.copy(), d.ncon


@needs_warp
@pytest.mark.timeout(600)
def test_warp_rollout_matches_mujoco_c_per_environment(model):
    assert not jax.config.jax_enable_x64
    standing = icub.standing_qpos(model)
    starts = np.stack([standing, standing])
    starts[1, :3] += OFFSET
    qref = standing[7:]
    ctrl = _pd(jnp.asarray(qref, jnp.float32))
    fn = jax.jit(warp_physics.rollout(model, standing, ctrl, N_STEPS))
    out = np.asarray(fn(jnp.asarray(starts, jnp.float32)))
    assert out.shape == (2, model.nq) and out.dtype == np.float32
    refs = [_c_rollout(model, q, qref, N_STEPS) for q in starts]
    devs = [np.abs(out[i] - refs[i][0]).max() for i in range(2)]
    print(f"Warp vs C, {N_STEPS} steps: max |dqpos| = {devs[0]:.2e}, {devs[1]:.2e}")
    assert max(devs) < WARP_QPOS_ATOL
    assert np.abs(out[1] - out[0]).max() > 100 * WARP_QPOS_ATOL  # the worlds stayed apart
    # The comparison means something only if the robot stood on its 8 sole contacts.
    assert refs[0][1] == 8 and abs(refs[0][0][2] - standing[2]) < 0.01


def test_bench_refuses_unknown_physics_impl():
    from jaxdmpc.benchmarks.rollout import _physics_impls

    with pytest.raises(ConfigError, match="physics_impls.*'mjwarp'.*jax, warp"):
        _physics_impls(("jax", "mjwarp"))
    assert _physics_impls(("jax", "warp")) == ("jax", "warp")


@needs_warp
@pytest.mark.timeout(600)
def test_bench_warp_row_times_the_same_physics_as_the_jax_row():
    """The benchmark's Warp row against the JAX implementation's held-control rollout (the
    ratio's reference), 10 steps from the standing start: the same physics to float32 noise
    (before the held robot's collapse turns chaotic, ~25 steps)."""
    from mujoco import mjx

    from jaxdmpc.benchmarks.rollout import _warp_row
    from jaxdmpc.sim import closed_loop as cl

    robot = cl.make_robot(cl.SimConfig(), 0.53)
    hold = jnp.zeros((robot.model.nu,), jnp.float32)
    d0 = cl.initial_data(robot)
    n = 10

    def jax_plain(qpos):
        def step(d, _):
            with jax.numpy_rank_promotion("allow"):
                return mjx.step(robot.mjx_model, d.replace(ctrl=hold)), None

        return jax.lax.scan(step, d0.replace(qpos=qpos), None, length=n)[0].qpos

    qpos = jnp.stack([d0.qpos, d0.qpos.at[2].add(0.01)])
    ref = jax.jit(jax.vmap(jax_plain))(qpos)
    row = _warp_row(robot, hold, n, qpos, ref, repeats=1)
    assert row["impl"] == "warp" and row["steps"] == n and row["finite"]
    assert row["physics_steps_per_s"] > 0 and row["first_call_s"] >= 0
    print(f"warp vs jax, {n} steps: {row['max_abs_qpos_diff_vs_jax']:.1e}")
    assert row["max_abs_qpos_diff_vs_jax"] < JAX_WARP_QPOS_ATOL
