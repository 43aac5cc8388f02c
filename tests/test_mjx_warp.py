"""MJX's Warp implementation of the iCub's physics (jaxdmpc.sim.warp_physics) against MuJoCo C.

warp-lang is in the ``test`` extra, so these tests run wherever the README's install ran.
Warp runs here on its CPU backend (slow: ~30 ms a step for eight worlds on 2 cores; its
kernels take ~1 min to build on a cold cache). One rollout is compiled: 200 PD-held steps
(known_problems.py's law: without control the robot collapses, a chaotic fall in which the JAX
implementation drifts from C as far as Warp does, 5e-4 rad by step 50) vmapped over eight
environments started at different poses, each compared with its own MuJoCo C rollout. Eight
standing robots hold 64 contacts, more than MJX's default Warp capacity of 48 for all worlds
together: the test fails if :func:`warp_physics.put` stops sizing the capacities for the
batch (the overflowed worlds sink through the floor and report Warp's overflow flag).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from known_problems import pd_hold

from jaxdmpc.errors import ConfigError
from jaxdmpc.sim import icub, warp_physics

N_STEPS = 200  # 0.4 s at 2 ms, as test_icub_model.py's MJX-vs-C test
BATCH = 8  # 8 x 8 sole contacts > MJX's default naconmax of 48
# Warp (float32) against MuJoCo C (float64), same model, options and PD law, 200 steps:
# measured max |dqpos| 1.6e-7 and 2.7e-7 rad on two environments (2-core CPU, 2026-12-16;
# the JAX implementation's test measures 1.0e-5 on its batched step). 1e-5 is a ~40x
# margin; a modelling difference (an option the Warp port reads otherwise) or a dropped
# contact shows within a few steps at > 1e-3.
WARP_QPOS_ATOL = 1e-5
# Environment i starts i mm forward; the odd ones also 2 cm higher (they drop onto the
# floor): the trajectories differ by far more than the tolerance, so a batch rule that mixed
# the worlds up would fail.
DROP = 0.02
# Warp against the JAX implementation: Warp is within 3e-7 of C (above), so their difference
# is the JAX implementation's own error against C, which test_icub_model.py bounds by 1e-4
# (MJX_QPOS_ATOL; measured 1e-5 at 200 steps). Measured here: 5.8e-6 after 10 steps.
JAX_WARP_QPOS_ATOL = 1e-4


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return icub.build_icub()


def _c_rollout(model, qpos0, qref, n):
    d = mujoco.MjData(model)
    d.qpos[:] = qpos0
    mujoco.mj_forward(model, d)
    for _ in range(n):
        d.ctrl[:] = pd_hold(d.qpos, d.qvel, qref)
        mujoco.mj_step(model, d)
    return d.qpos.copy(), d.ncon


def test_warp_is_available():
    """The test extra installs warp-lang: an import failure is an error here, not a skip."""
    assert warp_physics.available()


@pytest.mark.timeout(600)
def test_warp_rollout_matches_mujoco_c_per_environment(model):
    assert not jax.config.jax_enable_x64
    standing = icub.standing_qpos(model)
    starts = np.stack([standing] * BATCH)
    starts[:, 0] += 1e-3 * np.arange(BATCH)
    starts[1::2, 2] += DROP
    qref = standing[7:]
    qref32 = jnp.asarray(qref, jnp.float32)
    fn = jax.jit(
        warp_physics.rollout(
            model, standing, lambda q, v: pd_hold(q, v, qref32), N_STEPS, n_worlds=BATCH
        )
    )
    out, overflow = fn(jnp.asarray(starts, jnp.float32))
    out = np.asarray(out)
    assert out.shape == (BATCH, model.nq) and out.dtype == np.float32
    np.testing.assert_array_equal(np.asarray(overflow), 0)  # every contact had room
    refs = [_c_rollout(model, q, qref, N_STEPS) for q in starts]
    devs = np.array([np.abs(out[i] - refs[i][0]).max() for i in range(BATCH)])
    print(f"Warp vs C, {N_STEPS} steps, {BATCH} environments: max |dqpos| = {devs.max():.2e}")
    assert devs.max() < WARP_QPOS_ATOL
    assert np.abs(out[1] - out[0]).max() > 100 * WARP_QPOS_ATOL  # the worlds stayed apart
    # The comparison means something only if the robots stood on their 8 sole contacts.
    assert all(ncon == 8 for _, ncon in refs)
    assert abs(refs[0][0][2] - standing[2]) < 0.01


@pytest.mark.timeout(600)
def test_bench_warp_row_times_the_same_physics_as_the_jax_row():
    """The benchmark's Warp row against its JAX plain-physics row (``held_physics``, the
    ratio's reference), 10 steps from the standing start: the same physics to the JAX
    implementation's own tolerance (before the held robot's collapse turns chaotic)."""
    from jaxdmpc.benchmarks.rollout import _warp_row, held_physics
    from jaxdmpc.sim import closed_loop as cl

    robot = cl.make_robot(cl.SimConfig(), 0.53)
    hold = jnp.zeros((robot.model.nu,), jnp.float32)
    d0 = cl.initial_data(robot)
    n = 10
    qpos = jnp.stack([d0.qpos, d0.qpos.at[2].add(0.01)])
    ref = jax.jit(cl.rollout_batch(held_physics(robot, d0, hold, n)))(qpos)
    row = _warp_row(robot, hold, n, qpos, ref, repeats=1)
    assert row["impl"] == "warp" and row["steps"] == n and row["finite"]
    assert row["overflowed_worlds"] == 0 and row["naconmax"] == 2 * warp_physics.CONTACTS_PER_WORLD
    print(f"warp vs jax, {n} steps: {row['max_abs_qpos_diff_vs_jax']:.1e}")
    assert row["max_abs_qpos_diff_vs_jax"] < JAX_WARP_QPOS_ATOL


def test_bench_refuses_unknown_physics_impl():
    from jaxdmpc.benchmarks.rollout import _physics_impls

    with pytest.raises(ConfigError, match="physics_impls.*'mjwarp'.*jax, warp"):
        _physics_impls(("jax", "mjwarp"))
    assert _physics_impls(("jax", "warp")) == ("jax", "warp")
    with pytest.raises(ConfigError, match="n_worlds"):
        warp_physics.put(icub.build_icub(), np.zeros(39), n_worlds=0)
