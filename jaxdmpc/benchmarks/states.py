"""Benchmark and test states: of problem (11a), the nominal walking state and pushed
variants; of the whole-body QP, the standing iCub (:func:`standing_wbc_inputs`).

A push is a CoM velocity increment in m/s; 0.6 m/s lateral moves the capture point about
0.14 m, beyond the iCub sole's half-width: a strong push.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..problem import DMPCConfig, default_weights, make_problem

PUSHES = {
    "nominal": (0.0, 0.0),
    "lateral_0.3": (0.0, 0.3),
    "lateral_0.6": (0.0, 0.6),
    "longitudinal_0.4": (0.4, 0.0),
    "diagonal": (-0.3, -0.4),
}


def walking_reference(cfg: DMPCConfig) -> np.ndarray:
    """A ZMP reference in the middle of a walk: the support moves to the left foot at step 20."""
    N = cfg.n_preview
    i = np.arange(N)
    zref = np.zeros((N, 2))
    zref[:, 0] = 0.0225 * i * cfg.dt / 0.3
    zref[:, 1] = np.where(i < 20, 0.0, 0.068)
    return zref


def walking_problem(cfg: DMPCConfig, push=(0.0, 0.0), dtype=jnp.float32, **weights):
    """The walking state of :func:`walking_reference` with a CoM velocity increment ``push``."""
    c0 = np.array([[0.0, 0.0], [0.1, 0.05], [0.0, 0.0]])
    c0[1] += np.asarray(push)
    w = default_weights(dtype, **weights)
    return make_problem(cfg, c0, [0.53, 0.0, 0.0], walking_reference(cfg), weights=w, dtype=dtype)


def bound_active_problems(cfg: DMPCConfig, dtype=jnp.float32) -> dict:
    """States at whose optimum of (11a) constraint (2) binds (found in review).

    ``falling``: the CoM 0.8 m high, falling at 0.5 m/s and accelerating down at -9 m/s^2
    (the bound is -g + margin = -9.31), the CoP reference at the origin. ``dropping``: the
    walking state with a height reference 8 cm below the CoM and stiff height tracking,
    Omega_z = (300, 10, 0.05): the optimum drops at the bound for the first steps.
    """
    w = default_weights(dtype)
    falling = make_problem(
        cfg, [[0, 0], [0.1, 0], [0, 0]], [0.8, 0.5, -9.0], np.zeros((cfg.n_preview, 2)),
        z_ref=[0.53, 0, 0], dtype=dtype, weights=w,
    )  # fmt: skip
    dropping = make_problem(
        cfg, [[0, 0], [0.1, 0.05], [0, 0]], [0.53, 0, 0], walking_reference(cfg),
        z_ref=[0.45, 0, 0], dtype=dtype,
        weights=default_weights(dtype, Omega_z=(300.0, 10.0, 0.05)),
    )  # fmt: skip
    return {"falling": falling, "dropping": dropping}


def random_pushed_problems(cfg: DMPCConfig, n: int, seed: int = 0, dtype=jnp.float32):
    """n walking states with pushes drawn uniformly in a disc of 0.6 m/s, stacked for vmap."""
    rng = np.random.default_rng(seed)
    r = 0.6 * np.sqrt(rng.uniform(size=n))
    a = rng.uniform(0, 2 * np.pi, size=n)
    base = walking_problem(cfg, dtype=dtype)
    dv = jnp.asarray(np.stack([r * np.cos(a), r * np.sin(a)], -1), dtype)
    import jax

    return jax.vmap(lambda d: base._replace(c0=base.c0.at[1].add(d)))(dv)


def standing_wbc_inputs(wcfg, com_height: float = 0.53):
    """The standing iCub's first whole-body QP inputs: (robot, data, measurement, targets,
    posture) at the initial double support of a two-step walk schedule, CoM reference at
    the measured CoM, torso reference zero. ``wcfg``: the :class:`jaxdmpc.wbc.WBCConfig`
    whose CoM gains the targets carry."""
    import jax

    from .. import gait, wbc
    from ..sim import closed_loop as cl
    from ..sim import measure

    sim = cl.SimConfig()
    robot = cl.make_robot(sim, com_height)
    plan = gait.WalkPlan(step_width=0.15, n_steps=2, initial_double_support=0.1)
    sched = cl.make_schedule(plan, sim, DMPCConfig(), robot, 0.2, (), 1.0)
    d0 = cl.initial_data(robot)
    with jax.numpy_rank_promotion("allow"):  # jitted: op by op it took 5 s (2-core CPU)
        meas = jax.jit(lambda d: measure.measure(robot.idx, d, d.qacc))(d0)
    f32 = jnp.float32
    tgt = wbc.Targets(
        com=jnp.stack([meas.com[0], jnp.zeros(3, f32), jnp.zeros(3, f32)]),
        torso=jnp.zeros((3, 3), f32),
        torso_weight=jnp.asarray(1.0, f32),
        stance=sched.stance[0],
        swing=sched.swing[0],
        com_gains=jnp.asarray([[wcfg.kp_com] * 3, [wcfg.kd_com] * 3], f32),
        torso_nominal=jnp.asarray(robot.torso_nominal, f32),
        foot_nominal=jnp.asarray(robot.foot_nominal, f32),
    )
    return robot, d0, meas, tgt, jnp.asarray(robot.q_posture, f32)


@functools.partial(jax.jit, static_argnums=0)
def _stages_measured(robot, dx):
    """MJX's position and velocity stages and the measurement, jitted once per robot: called
    op by op they took about 45 s a state on the 2-core CPU (the tests' QP states)."""
    from mujoco import mjx

    from ..sim import measure

    with jax.numpy_rank_promotion("allow"):
        dx = mjx.fwd_velocity(robot.mjx_model, mjx.fwd_position(robot.mjx_model, dx))
        return measure.measure(robot.idx, dx, dx.qacc)


def rollout_wbc_inputs(robot, rollout, schedule, j: int, com_offset: float = 0.01):
    """Whole-body QP inputs rebuilt at planner instant ``j`` of a rollout kept with
    ``keep_frames=True``: (measurement, targets, posture). The state is the frame's (qpos,
    qvel) through MJX's position and velocity stages; the contact flags are the rollout's
    record at that step (forces are not in the rebuilt data); the CoM reference is the
    measured CoM moved by ``com_offset`` (m) forward and sideways, the torso task off, the
    CoM gains the controller's default (kp 50, kd 14), as in the closed-loop QP tests."""
    import mujoco
    from mujoco import mjx

    from .. import wbc
    from ..sim import closed_loop as cl

    k = j * cl.SimConfig().substeps
    d = mujoco.MjData(robot.model)
    d.qpos[:], d.qvel[:] = rollout.plans.qpos[j], rollout.plans.qvel[j]
    with jax.numpy_rank_promotion("allow"):
        meas = _stages_measured(robot, mjx.put_data(robot.model, d))
    meas = meas._replace(in_contact=jnp.asarray(rollout.steps.contact[k] | True))
    com_ref = np.asarray(meas.com).copy()
    com_ref[0, :2] += com_offset
    f32 = jnp.float32
    tgt = wbc.Targets(
        com=jnp.asarray(com_ref, f32),
        torso=jnp.zeros((3, 3), f32),
        torso_weight=f32(0.0),
        stance=schedule.stance[k],
        swing=schedule.swing[k],
        com_gains=jnp.asarray([[50.0] * 3, [14.0] * 3], f32),
        torso_nominal=jnp.asarray(robot.torso_nominal, f32),
        foot_nominal=jnp.asarray(robot.foot_nominal, f32),
    )
    return meas, tgt, jnp.asarray(robot.q_posture, f32)
