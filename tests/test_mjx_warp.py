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
