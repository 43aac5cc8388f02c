r"""The pushed-walking iCub in MJX under a planner and the whole-body QP (Fig. 7), one ``lax.scan``.

Time has two rates. The physics and the whole-body controller run every ``physics_dt``
(MuJoCo's ``timestep``, 2 ms by default); the planner every ``planner_period`` (10 ms, a
whole number of physics steps). The rollout is a scan over planner periods whose body is a
scan over the physics steps of one period, so that under ``vmap`` nothing is computed for a
planner that is not due (a ``lax.cond`` would run both branches).

One physics step is ``mjx.step`` cut in two at the control input (same calls, same order):
``fwd_position`` + ``fwd_velocity`` of the current state (kinematics, mass matrix, bias,
contacts), then the measurement and the controller, then ``fwd_actuation`` +
``fwd_acceleration`` + the constraint solver + ``euler`` with the controller's torques and the
push on the waist (``xfrc_applied``). The contact forces measured at a step are those the
constraint solver applied in the previous one (a force sensor's one-sample delay), at the
contact points that solve used (:func:`jaxdmpc.sim.measure.solved_contacts`, taken before
``euler``: the next ``fwd_position`` rebuilds the contacts, and may put a sole's corners in
other slots).

Planners (Fig. 7), each giving over the coming period a CoM and torso reference as a cubic in
the time since the planner ran, :math:`x(\tau) = x_0 + \dot x_0\tau + \ddot x_0\tau^2/2 +
j\tau^3/6`:

* ``dmpc``: problem (11a) and the torso stage (11b) from the *measured* CoM, height and torso
  positions and velocities (:mod:`jaxdmpc.dual_decomposition`), warm-started from the
  previous solution; the reference starts at that state with the first jerks (u, v, w).
  The accelerations of the initial state are the running plan's (the previous segment at
  the end of its period): the joint accelerations of a 2 ms contact simulation are too
  noisy to start a jerk-integrator preview from (measured: with them the DMPC framework
  fell in the first single support). CoM height and torso orientation are tracked as
  top-priority tasks, the height with the CoM gains ``wbc.kp_com`` (or with the baselines'
  stiff height PD when ``wbc.dmpc_height_pd``).
* ``zmp_preview``: Kajita's preview control designed at the planner period, run on its own
  cart-table state (a pattern generator; the robot's state enters only through the
  whole-body controller's CoM feedback). Height: a constant reference under a stiff PD
  (``wbc.kp_height``); torso: posture task only.
* ``linear_mpc``: Wieber's unconstrained MPC from the measured CoM state, height and torso as
  for ``zmp_preview``. The paper's baseline, "an unconstrained implementation of the ZMP
  Preview Control as described in [2]", reads as either of the two (its reference list is
  not in our copy): the reports set the DMPC against both (``comparison.paper_claims``).
* ``constrained_mpc``: Wieber's linear MPC with the previewed ZMP constrained to the planned
  support (:mod:`jaxdmpc.baselines.constrained_mpc`), from the measured state like
  ``linear_mpc``, its ADMM state carried from one planner call to the next (unshifted: the
  planner period is shorter than the preview step); height and torso as for ``zmp_preview``.
* any other name: a :class:`jaxdmpc.planners.Planner` (registered or an import spec), called
  every planner period with the state the DMPC gets (measured positions and velocities, the
  running plan's accelerations); its height and torso are tracked as the DMPC's where it
  plans them (``Planner.height``, ``Planner.torso``), else as for ``zmp_preview``.

Not modelled in the whole-body QP: the joint ranges (MuJoCo enforces them as constraint
forces the QP does not see; at the standing pose the nearest are 0.175 rad away, shoulder
pitch, and 0.235 rad, ankle pitch; the 0.3 rad torso swing of ZMP preview's hip strategy
under twice the paper's push would come within about 0.05 rad of torso_pitch's -0.349 rad
if it were all in that joint).
Recorded signals: the CoP and nu of step k come from the contact forces of step k - 1 (one
sample of sensor delay) and are compared with the reference of step k: a lag of at most
1.9 mm of reference motion, 0.9 mm RMS in the critical windows of the default walk, the same
for every framework. The fall test (CoM below 0.7 of its reference height, or the chest
tilted past 0.7 rad) catches a rigid lean about the ankles at 45-49 degrees: a fall that
starts within about 0.5 s of the end of a rollout can go unflagged.

Failures are caught, flagged per step and handled in defined safe modes, never propagated:

* whole-body QP non-finite → joint PD to the standing posture for that step (``wbc_failed``);
* planner non-finite → for that period the reference holds the current position (the
  measured one; with ``sim.planner_state="planned"`` the plan's) at rest: zero velocity,
  acceleration and jerk, so that the whole-body controller's PD stops the robot there
  (``planner_failed``);
* non-finite physics state → the state freezes at the last finite one and the rollout is
  marked ``stopped`` for good;
* a fall (CoM below ``fall_height_ratio`` of its nominal height, or torso tilt beyond
  ``fall_tilt``) is recorded with its time; the simulation goes on.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from .. import batching, fused, gait, planners, support, wbc
from .. import dual_decomposition as dd
from ..baselines import constrained_mpc, linear_mpc, zmp_preview
from ..errors import ConfigError
from ..linalg import true_float32
from ..planners import BUILTIN as PLANNERS  # noqa: F401  (the built-in planners' names)
from ..problem import DMPCConfig, PreviewProblem, Weights
from . import icub, measure
from .settings import SimConfig


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
    """A built iCub with its standing pose (host side; hashable by identity).

    model: the ``MjModel``; mjx_model: its ``mjx.put_model``; idx: :class:`RobotIndex`;
    qpos0: standing configuration (nq,); q_posture: its joint angles (nu,);
    torso_nominal, foot_nominal: chest (3, 3) and sole (2, 3, 3) orientations standing;
    sole_height: sole-centre height standing, m; com0: standing CoM (3,), m.
    """

    model: mujoco.MjModel
    mjx_model: object
    idx: measure.RobotIndex
    qpos0: np.ndarray
    q_posture: np.ndarray
    torso_nominal: np.ndarray
    foot_nominal: np.ndarray
    sole_height: float
    com0: np.ndarray

    def __hash__(self):
        return id(self)


def standing_pose(model: mujoco.MjModel, com_height: float) -> np.ndarray:
    """Standing qpos facing +x (base yawed by pi), sole centres' midpoint at the origin, knee
    bend chosen by bisection so that the CoM is at ``com_height`` (m)."""
    d = mujoco.MjData(model)

    def pose(bend):
        q = icub.standing_qpos(model, bend)
        q[3:7] = [0.0, 0.0, 0.0, 1.0]  # yaw pi: the iCub's root x points backwards
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        return q, d.subtree_com[0].copy()

    lo, hi = 0.0, 1.2
    q, com = pose(lo)
    if com[2] < com_height:
        raise ConfigError(
            "scenario.com_height", com_height, f"at most the straight-leg CoM height {com[2]:.3f} m"
        )
    q_hi, com_hi = pose(hi)
    if com_hi[2] > com_height:
        raise ConfigError(
            "scenario.com_height", com_height, f"at least {com_hi[2]:.3f} m (knees bent 1.2 rad)"
        )
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        _, com = pose(mid)
        lo, hi = (mid, hi) if com[2] > com_height else (lo, mid)
    q, _ = pose(0.5 * (lo + hi))
    d.qpos[:] = q
    mujoco.mj_kinematics(model, d)
    soles = [d.geom_xpos[model.geom(g).id] for g in icub.SOLE_GEOMS]
    q[0:2] -= 0.5 * (soles[0][:2] + soles[1][:2])
    return q


def make_robot(cfg: SimConfig, com_height: float, mu: float = 0.5) -> Robot:
    """Build the iCub (floor friction ``mu``), its standing pose at ``com_height``, for MJX."""
    from mujoco import mjx

    model = icub.build_icub(cfg.robot, friction=mu, timestep=cfg.physics_dt)
    idx = measure.robot_index(model)
    q0 = standing_pose(model, com_height)
    d = mujoco.MjData(model)
    d.qpos[:] = q0
    mujoco.mj_forward(model, d)
    return Robot(
        model=model,
        # this process's device: MJX's default, jax.devices()[0], belongs to process 0
        # under jax.distributed
        mjx_model=mjx.put_model(model, device=jax.local_devices()[0]),
        idx=idx,
        qpos0=q0,
        q_posture=q0[idx.actuated_qpos].copy(),
        torso_nominal=d.xmat[idx.torso_body].reshape(3, 3).copy(),
        foot_nominal=np.stack([d.xmat[b].reshape(3, 3) for b in idx.foot_bodies]),
        sole_height=float(np.mean([d.geom_xpos[g][2] for g in idx.sole_geoms])),
        com0=d.subtree_com[0].copy(),
    )


class Schedule(NamedTuple):
    """Everything time-dependent of one rollout, sampled on the host (arrays; vmap-able).

    T physics steps, J = T / substeps planner periods.
    stance: (T, 2) bool planned stance (left, right); swing: (T, 2, 3, 3) sole-centre
    (pos, vel, acc); zmp: (T, 2) ZMP reference; push: (T, 3) waist force, N;
    preview: (J, N, 2) ZMP reference on the DMPC's preview grid after each planner instant;
    zmp_planner: (J + N_L + 1, 2) the reference at the planner period (ZMP preview control);
    support_a, support_d: (J, N, 2) the planned support on the preview grid
    (:func:`jaxdmpc.support.segments`; the constrained MPC).
    """

    stance: jnp.ndarray
    swing: jnp.ndarray
    zmp: jnp.ndarray
    push: jnp.ndarray
    preview: jnp.ndarray
    zmp_planner: jnp.ndarray
    support_a: jnp.ndarray
    support_d: jnp.ndarray


push_profile = gait.push_profile
"""Rectangular pushes sampled at t, shape=(T, 3), N: :func:`jaxdmpc.gait.push_profile`."""


def make_schedule(
    plan: gait.WalkPlan,
    sim: SimConfig,
    dmpc: DMPCConfig,
    robot: Robot,
    duration: float,
    pushes=(),
    push_amplitude: float = 1.0,
    zmp_preview_steps: int = 100,
) -> Schedule:
    """Sample the walk and the pushes for a rollout of ``duration`` s (rounded down to whole
    planner periods)."""
    n_sub = sim.substeps
    J = int(math.floor(duration / sim.planner_period + 1e-9))
    if J < 1:
        raise ConfigError(
            "scenario.duration", duration, f">= one planner period {sim.planner_period} s"
        )
    T = J * n_sub
    dt = sim.physics_dt
    t = np.arange(T + 2) * dt
    ref = gait.sample(plan, t)
    stance = np.stack([ref.swing_foot != gait.LEFT, ref.swing_foot != gait.RIGHT], -1)
    pos = np.zeros((T + 2, 2, 3))
    pos[:, 0, :2], pos[:, 1, :2] = ref.left, ref.right
    lift = 64.0 * sim.lift_height * ref.swing_phase**3 * (1.0 - ref.swing_phase) ** 3
    pos[:, 0, 2] = np.where(ref.swing_foot == gait.LEFT, lift, 0.0)
    pos[:, 1, 2] = np.where(ref.swing_foot == gait.RIGHT, lift, 0.0)
    pos[..., 2] += robot.sole_height
    vel = np.gradient(pos, dt, axis=0)
    acc = np.gradient(vel, dt, axis=0)
    swing = np.stack([pos, vel, acc], axis=2)[:T]  # (T, 2, 3, 3)
    tp = np.arange(J) * sim.planner_period
    grid = tp[:, None] + dmpc.dt * np.arange(1, dmpc.n_preview + 1)[None]
    on_grid = gait.sample(plan, grid.reshape(-1))
    preview = on_grid.zmp.reshape(J, dmpc.n_preview, 2)
    seg_a, seg_d = (x.reshape(J, dmpc.n_preview, 2) for x in support.segments(on_grid))
    tz = np.arange(J + zmp_preview_steps + 1) * sim.planner_period
    zmp_planner = gait.sample(plan, tz).zmp
    f = jnp.float32
    return Schedule(
        stance=jnp.asarray(stance[:T]),
        swing=jnp.asarray(swing, f),
        zmp=jnp.asarray(ref.zmp[:T], f),
        push=jnp.asarray(push_profile(t[:T], pushes, push_amplitude), f),
        preview=jnp.asarray(preview, f),
        zmp_planner=jnp.asarray(zmp_planner, f),
        support_a=jnp.asarray(seg_a, f),
        support_d=jnp.asarray(seg_d, f),
    )


class StepRecord(NamedTuple):
    """Per physics step (leading axis T): com (T, 3, 3); torso (T, 2) tilt angles (x, y), rad;
    cop (T, 2); nu (T,); fz (T,); foot_force (T, 2, 3); contact (T, 2) contact mask of the
    QP; foot_vel (T, 2, 3); friction_use (T, 2) each sole's friction use in [0, 1] (1: it
    slides; :mod:`jaxdmpc.sim.measure`); tau (T, nu); wbc_converged, wbc_failed (T,) bool;
    wbc_iterations (T,) int; push (T, 3); fallen, stopped (T,) bool (sticky): fallen[k]
    judges the state recorded at k (its com, torso); stopped[k] says that the step from k
    gave a non-finite state (frozen at k's from then on)."""

    com: jnp.ndarray
    torso: jnp.ndarray
    cop: jnp.ndarray
    nu: jnp.ndarray
    fz: jnp.ndarray
    foot_force: jnp.ndarray
    contact: jnp.ndarray
    foot_vel: jnp.ndarray
    friction_use: jnp.ndarray
    tau: jnp.ndarray
    wbc_converged: jnp.ndarray
    wbc_failed: jnp.ndarray
    wbc_iterations: jnp.ndarray
    push: jnp.ndarray
    fallen: jnp.ndarray
    stopped: jnp.ndarray


class PlanRecord(NamedTuple):
    """Per planner period (leading axis J): iterations (J,) int; flags (J, 5) DMPC flags
    (converged, measured_outside_cone, nonfinite, line_search_failed, outside_cone; for
    ``constrained_mpc`` column 4 is "plan outside the support"; for every planner but the
    DMPC, column 2 is set and column 0 cleared where the call failed; column 0 of a custom
    planner is its ``Command.converged``);
    failed (J,) bool; log: the DMPC IterationLog (J, max_iter) or None; qpos (J, nq), qvel
    (J, nv): the state at each planner instant (``keep_frames``: rendering, QP checks) or
    None."""

    iterations: jnp.ndarray
    flags: jnp.ndarray
    failed: jnp.ndarray
    log: dd.IterationLog | None
    qpos: jnp.ndarray | None
    qvel: jnp.ndarray | None


class Rollout(NamedTuple):
    steps: StepRecord
    plans: PlanRecord


class _Segment(NamedTuple):
    """A planner's reference over one period: start states and jerks (cubic in tau)."""

    c: jnp.ndarray  # (3, 2)
    u: jnp.ndarray  # (2,)
    z: jnp.ndarray  # (3,)
    v: jnp.ndarray  # ()
    a: jnp.ndarray  # (3, 2) torso angles (x, y)
    w: jnp.ndarray  # (2,)


def _cubic(x0, j, tau):
    """(pos, vel, acc) at tau of a state (3, ...) under constant jerk j."""
    p = x0[0] + x0[1] * tau + 0.5 * x0[2] * tau**2 + j * tau**3 / 6.0
    v = x0[1] + x0[2] * tau + 0.5 * j * tau**2
    a = x0[2] + j * tau
    return jnp.stack([p, v, a])


def torso_tilt(robot_torso_nominal, meas: measure.Measurement, qacc):
    """Torso (angle, rate, acc) about world x, y: shape=(3, 2), from the chest rotation."""
    e = wbc.rotation_log(meas.torso_rot @ jnp.asarray(robot_torso_nominal).T)
    acc = meas.J_torso @ qacc + meas.dJdq_torso
    return jnp.stack([e[:2], meas.torso_omega[:2], acc[:2]])


def _with_rank_promotion(fn):
    def wrapped(*a, **k):
        with jax.numpy_rank_promotion("allow"):
            return fn(*a, **k)

    return wrapped


def _finish_step(m, d, tau, push, idx):
    """Second half of mjx.step with the controller's torques and the push applied: (the
    next data, :func:`measure.solved_contacts` of this step's solve, for the measurement of
    the next data)."""
    from mujoco import mjx
    from mujoco.mjx._src import solver as mjx_solver

    xfrc = jnp.zeros_like(d.xfrc_applied).at[idx.waist_body, :3].set(push)
    d = d.replace(ctrl=tau.astype(d.ctrl.dtype), xfrc_applied=xfrc)
    d = mjx.fwd_actuation(m, d)
    d = mjx.fwd_acceleration(m, d)
    d = mjx_solver.solve(m, d)
    contacts = measure.solved_contacts(idx, d)
    d = mjx.euler(m, d)
    d = mjx.fwd_position(m, d)
    d = mjx.fwd_velocity(m, d)
    return d, contacts


@true_float32
def initial_data(robot: Robot, mjx_model=None):
    """mjx.Data at the standing pose after a full forward (contacts and forces present).

    The forward is jitted: called outside a trace (the benchmarks, the tests' standing
    inputs), MJX's forward dispatched op by op took 45 s on a 2-core CPU, against 10 s to
    compile it; inside the closed loop's trace it is inlined as before."""
    from mujoco import mjx

    m = robot.mjx_model if mjx_model is None else mjx_model
    with jax.numpy_rank_promotion("allow"):
        d = mjx.make_data(robot.model, device=jax.local_devices()[0])
        d = d.replace(qpos=jnp.asarray(robot.qpos0, jnp.float32))
        d = jax.jit(mjx.forward)(m, d)
    return d


@true_float32
def rollout(
    planner: str,
    robot: Robot,
    sim: SimConfig,
    wbc_cfg: wbc.WBCConfig,
    dmpc_cfg: DMPCConfig,
    weights: Weights,
    schedule: Schedule,
    z_ref: float,
    mjx_model=None,
    zmp_gains: zmp_preview.ZMPPreviewGains | None = None,
    lmpc_r: float = 1e-6,
    keep_log: bool = False,
    keep_frames: bool = False,
    progress=None,
    cmpc: constrained_mpc.ConstrainedMPCConfig | None = None,
) -> Rollout:
    """One closed-loop rollout (pure JAX; jit it, vmap it over ``schedule``, ``weights`` and
    ``mjx_model`` fields such as ``geom_friction``).

    Args:
      planner: a built-in name (:data:`jaxdmpc.planners.BUILTIN`) or one that
        :func:`jaxdmpc.planners.get` resolves to a :class:`~jaxdmpc.planners.Planner` (static).
      robot, sim, wbc_cfg, dmpc_cfg: static settings.
      weights: DMPC weights (traced; ``weights.mu`` is the planner's friction estimate).
      schedule: from :func:`make_schedule`.
      z_ref: nominal CoM height, m.
      mjx_model: the MJX model to step (default ``robot.mjx_model``); pass a friction batch
        member to vary the floor.
      zmp_gains: preview gains designed at ``sim.planner_period`` (``zmp_preview``).
      lmpc_r: jerk weight of the linear MPC.
      keep_log: keep the DMPC's per-iteration log of every planner call.
      keep_frames: keep qpos at every planner instant (for rendering).
      progress: a host function called with the planner-period index every 25 periods
        (``jax.debug.callback``), e.g. to advance a progress bar.
      cmpc: the constrained MPC's settings (static; default
        :class:`~jaxdmpc.baselines.constrained_mpc.ConstrainedMPCConfig()`).
    """
    planners.check("planner", planner)
    if planner == "zmp_preview" and zmp_gains is None:
        raise ConfigError("zmp_gains", None, "preview gains for planner 'zmp_preview'")
    if planner == "zmp_preview":
        zmp_preview.check_gains(zmp_gains, sim.planner_period, z_ref, weights.gravity)
    _check_schedule(schedule, sim, dmpc_cfg)
    cmpc = constrained_mpc.ConstrainedMPCConfig() if cmpc is None else cmpc
    return _with_rank_promotion(_rollout)(
        planner, robot, sim, wbc_cfg, dmpc_cfg, weights, schedule, z_ref, mjx_model,
        zmp_gains, lmpc_r, keep_log, keep_frames, progress, cmpc,
    )  # fmt: skip


def _check_schedule(schedule: Schedule, sim: SimConfig, dmpc_cfg: DMPCConfig) -> None:
    """ConfigError unless the schedule's arrays fit the settings it runs under: J planner
    periods of ``sim.substeps`` physics steps each and the DMPC's preview. A schedule of
    another physics or planner period would be read clamped (an index past an array's end
    reads its last row) and run with the wrong timing, without an error."""
    J = schedule.preview.shape[0]
    T = J * sim.substeps
    for name in ("stance", "swing", "zmp", "push"):
        n = getattr(schedule, name).shape[0]
        if n != T:
            raise ConfigError(
                f"schedule.{name}", f"{n} rows",
                f"{T}: {J} planner periods of {sim.substeps} physics steps (make_schedule with "
                "the same SimConfig)",
            )  # fmt: skip
    N = dmpc_cfg.n_preview
    for name in ("preview", "support_a", "support_d"):
        shape = tuple(getattr(schedule, name).shape)
        if shape != (J, N, 2):
            raise ConfigError(
                f"schedule.{name}", f"shape {shape}",
                f"({J}, {N}, 2): the DMPC's n_preview (make_schedule with the same DMPCConfig)",
            )  # fmt: skip


def _rollout(
    planner, robot, sim, wbc_cfg, dmpc_cfg, weights, schedule, z_ref, mjx_model, zmp_gains,
    lmpc_r, keep_log, keep_frames, progress, cmpc,
):  # fmt: skip
    m = robot.mjx_model if mjx_model is None else mjx_model
    idx = robot.idx
    f32 = jnp.float32
    n_sub = sim.substeps
    J = schedule.preview.shape[0]
    N = dmpc_cfg.n_preview
    Tp = sim.planner_period
    q_post = jnp.asarray(robot.q_posture, f32)
    torso_nom = jnp.asarray(robot.torso_nominal, f32)
    foot_nom = jnp.asarray(robot.foot_nominal, f32)
    zr = jnp.broadcast_to(jnp.asarray([z_ref, 0.0, 0.0], f32), (N, 3))
    a_ref = jnp.zeros((N, 3, 2), f32)

    d0 = initial_data(robot, m)
    meas0 = measure.measure(idx, d0, d0.qacc)

    def problem(meas, prev: _Segment, k):
        # Measured positions and velocities; accelerations from the running plan (the
        # previous segment at the end of its period): the joint accelerations of a 2 ms
        # contact simulation are far too noisy to start a jerk-integrator preview from.
        tilt = torso_tilt(torso_nom, meas, jnp.zeros_like(meas.qd))
        c = jnp.stack([meas.com[0, :2], meas.com[1, :2], _cubic(prev.c, prev.u, Tp)[2]])
        z = jnp.stack([meas.com[0, 2], meas.com[1, 2], _cubic(prev.z, prev.v, Tp)[2]])
        a = jnp.stack([tilt[0], tilt[1], _cubic(prev.a, prev.w, Tp)[2]])
        if sim.planner_state == "planned":  # a pattern generator: the plan's own state
            first = k == 0  # the first plan starts from the measured robot
            c = jnp.where(first, c, _cubic(prev.c, prev.u, Tp))
            z = jnp.where(first, z, _cubic(prev.z, prev.v, Tp))
            a = jnp.where(first, a, _cubic(prev.a, prev.w, Tp))
        return PreviewProblem(c, z, a, schedule.preview[k], zr, a_ref, weights), c, z, a

    seg0 = _Segment(
        jnp.zeros((3, 2), f32), jnp.zeros((2,), f32), jnp.zeros((3,), f32),
        jnp.zeros((), f32), jnp.zeros((3, 2), f32), jnp.zeros((2,), f32),
    )  # fmt: skip
    # ----- planner state
    custom = planners.get(planner)
    custom = None if isinstance(custom, str) else custom
    ctx = planners.Context(dmpc_cfg.dt, N, Tp, float(z_ref), "mjx")

    def planner_input(c, z, a, k):
        return planners.PlannerInput(
            c, z, a, schedule.preview[k], schedule.support_a[k], schedule.support_d[k],
            weights, jnp.asarray(k, jnp.int32),
        )  # fmt: skip

    if custom is not None:
        _, c0, z0, a0 = problem(meas0, seg0, 0)
        ctrl0 = custom.init(ctx, planner_input(c0, z0, a0, 0))
    elif planner == "dmpc":
        p0, *_ = problem(meas0, seg0, 0)
        ctrl0 = dd.init_state(dmpc_cfg, p0)
    elif planner == "zmp_preview":
        win0 = gait.preview_window(
            schedule.zmp_planner, 0, zmp_gains.n_preview, include_current=True
        )
        # The measured position and velocity, at zero acceleration: the initial forward runs
        # without torques, and its CoM acceleration (0.8 m/s^2 forward) is a collapsing robot's.
        ctrl0 = zmp_preview.init(meas0.com[:, :2].at[2].set(0.0), zmp_gains, win0)
    elif planner == "constrained_mpc":
        op = constrained_mpc.operator(dmpc_cfg.dt, N, z_ref, weights.gravity, cmpc, f32)
        ctrl0 = constrained_mpc.cold_start(N, f32)
    else:
        ctrl0 = jnp.zeros((), f32)

    zc = jnp.asarray([z_ref, 0.0, 0.0], f32)

    def cart_segment(c, u):
        """A plan of the CoM alone (the baselines'): the height held at z_ref, no torso."""
        return _Segment(c, u, zc, jnp.zeros((), f32), jnp.zeros((3, 2), f32), jnp.zeros((2,), f32))

    def plan(ctrl, meas, prev, k, status):
        p, c, z, a = problem(meas, prev, k)
        iters = jnp.int32(0)
        flags = jnp.zeros((5,), bool)
        log = None
        if custom is not None:
            nxt, cmd = custom.step(ctx, ctrl, planner_input(c, z, a, k))
            u, v, w, iters, conv = planners.command_arrays(cmd, f32)
            seg = cart_segment(c, u)
            seg = seg._replace(z=z, v=v) if custom.height else seg
            seg = seg._replace(a=a, w=w) if custom.torso else seg
            ok = dd._finite(seg) & dd._finite(nxt)
            ctrl = jax.tree.map(lambda new, old: jnp.where(ok, new, old), nxt, ctrl)
            flags = flags.at[0].set(conv)
        elif planner == "dmpc":
            # Once fallen (or stopped) no iteration, unless sim.plan_after_fall: the plan is
            # outside every metric's span, and under vmap its max_iter solves would hold the
            # batch (SimConfig.plan_after_fall).
            active = None if sim.plan_after_fall else ~(status[0] | status[1])
            init = dd.warm_start(dmpc_cfg, p, ctrl, 0)
            sol = fused.solve_by_kernel(dmpc_cfg, p, init, active)
            seg = _Segment(c, sol.U[0], z, sol.V[0], a, sol.W[0])
            ok = dd._finite((sol.U[0], sol.V[0], sol.W[0])) & ~sol.flags.nonfinite
            ctrl = jax.tree.map(lambda new, old: jnp.where(ok, new, old), sol.state, ctrl)
            iters, flags = sol.iterations, jnp.stack(list(sol.flags))
            log = sol.log if keep_log else None
        elif planner == "zmp_preview":
            win = gait.preview_window(
                schedule.zmp_planner, k, zmp_gains.n_preview, include_current=True
            )
            nxt, u, _ = zmp_preview.step(zmp_gains, ctrl, win)
            seg = cart_segment(ctrl.x, u)
            ok = dd._finite(nxt)
            ctrl = jax.tree.map(lambda new, old: jnp.where(ok, new, old), nxt, ctrl)
        else:
            if planner == "constrained_mpc":
                sol = constrained_mpc.solve(
                    cmpc, op, c, schedule.preview[k], schedule.support_a[k],
                    schedule.support_d[k], ctrl,
                )  # fmt: skip
                u = sol.U[0]
                iters, flags = jnp.int32(cmpc.iterations), constrained_mpc.flags(sol)
                ok = dd._finite((u, sol.state))
                ctrl = jax.tree.map(lambda new, old: jnp.where(ok, new, old), sol.state, ctrl)
            else:
                u = linear_mpc.solve(
                    dmpc_cfg.dt, c, schedule.preview[k], z_ref, lmpc_r, weights.gravity
                ).U[0]
                ok = dd._finite(u)
            seg = cart_segment(c, u)
        # At rest at the current position: a segment with the running plan's velocity or
        # acceleration would carry them on for as long as the planner fails (the reference,
        # and the robot after it, would run away).
        rest = lambda x: x.at[1:].set(0.0)  # noqa: E731
        hold = _Segment(
            rest(c), jnp.zeros((2,), f32), rest(z), jnp.zeros((), f32), rest(a),
            jnp.zeros((2,), f32),
        )  # fmt: skip
        seg = jax.tree.map(lambda s, h: jnp.where(ok, s, h), seg, hold)
        if planner != "dmpc":  # flagged as the DMPC's own solve flags it (and reduced_sim)
            flags = flags.at[2].set(flags[2] | ~ok).at[0].set(flags[0] & ok)
        return ctrl, seg, (iters, flags, ~ok, log)

    plans_torso = planner == "dmpc" or (custom is not None and custom.torso)
    plans_height = planner == "dmpc" or (custom is not None and custom.height)
    torso_weight = jnp.asarray(1.0 if plans_torso else 0.0, f32)
    if plans_height and not wbc_cfg.dmpc_height_pd:
        gains = jnp.asarray([[wbc_cfg.kp_com] * 3, [wbc_cfg.kd_com] * 3], f32)
    else:
        gains = jnp.asarray(
            [[wbc_cfg.kp_com, wbc_cfg.kp_com, wbc_cfg.kp_height],
             [wbc_cfg.kd_com, wbc_cfg.kd_com, wbc_cfg.kd_height]], f32
        )  # fmt: skip

    def physics(carry, i):
        d, meas, seg, status, warm = carry
        fallen, stopped = status
        fallen_here = fallen  # the state recorded at this step (meas), judged one step ago
        k = i  # global physics step
        tau_p = (k % n_sub).astype(f32) * sim.physics_dt
        com_ref = jnp.concatenate(
            [_cubic(seg.c, seg.u, tau_p), _cubic(seg.z[:, None], seg.v[None], tau_p)], axis=1
        )
        a_xy = _cubic(seg.a, seg.w, tau_p)
        torso_ref = jnp.concatenate([a_xy, jnp.zeros((3, 1), f32)], axis=1)
        tgt = wbc.Targets(
            com=com_ref,
            torso=torso_ref,
            torso_weight=torso_weight,
            stance=schedule.stance[k],
            swing=schedule.swing[k],
            com_gains=gains,
            torso_nominal=torso_nom,
            foot_nominal=foot_nom,
        )
        res = wbc.solve(wbc_cfg, idx, meas, tgt, q_post, weights.mu, warm)
        qj = meas.q[idx.actuated_qpos]
        safe_tau = jnp.clip(
            sim.safe_kp * (q_post - qj) - sim.safe_kd * meas.qd[idx.actuated_dofs],
            -idx.torque_limit,
            idx.torque_limit,
        )
        wbc_failed = ~res.finite
        tau = jnp.where(wbc_failed, safe_tau, res.tau)
        d_new, solved = _finish_step(m, d, tau, schedule.push[k], idx)
        ok = dd._finite((d_new.qpos, d_new.qvel, d_new.qacc)) & ~stopped
        d_new = jax.tree.map(lambda a, b: jnp.where(ok, a, b), d_new, d)
        stopped = stopped | ~ok
        meas_new = measure.measure(idx, d_new, d_new.qacc, solved)
        meas_new = jax.tree.map(lambda a, b: jnp.where(ok, a, b), meas_new, meas)
        tilt = torso_tilt(torso_nom, meas_new, d_new.qacc)[0]
        fell = (meas_new.com[0, 2] < sim.fall_height_ratio * z_ref) | (
            jnp.linalg.norm(tilt) > sim.fall_tilt
        )
        fallen = fallen | fell
        rec = StepRecord(
            com=meas.com,
            torso=torso_tilt(torso_nom, meas, d.qacc)[0],
            cop=meas.cop,
            nu=meas.nu,
            fz=meas.fz,
            foot_force=meas.foot_force,
            contact=res.contact,
            foot_vel=meas.foot_vel[:, :3],
            friction_use=meas.friction_use,
            tau=tau,
            wbc_converged=res.converged,
            wbc_failed=wbc_failed,
            wbc_iterations=res.iterations,
            push=schedule.push[k],
            fallen=fallen_here,
            stopped=stopped,
        )
        return (d_new, meas_new, seg, (fallen, stopped), res.warm), rec

    def period(carry, j):
        d, meas, ctrl, prev, status, warm = carry
        ctrl, seg, prec = plan(ctrl, meas, prev, j, status)
        steps = j * n_sub + jnp.arange(n_sub)
        frame = (d.qpos, d.qvel) if keep_frames else (None, None)
        (d, meas, _, status, warm), recs = jax.lax.scan(
            physics, (d, meas, seg, status, warm), steps
        )
        if progress is not None:
            jax.lax.cond(
                j % 25 == 24,
                lambda: jax.debug.callback(progress, j + 1),
                lambda: None,
            )
        return (d, meas, ctrl, seg, status, warm), (recs, prec + frame)

    status0 = (jnp.zeros((), bool), jnp.zeros((), bool))
    # the whole-body QP's warm start (solver "admm"), carried from each control step to the next
    warm0 = wbc.cold_start(idx, f32) if wbc_cfg.solver == "admm" else None
    carry0 = (d0, meas0, ctrl0, seg0, status0, warm0)
    _, (recs, precs) = jax.lax.scan(period, carry0, jnp.arange(J))
    steps = jax.tree.map(lambda x: x.reshape((J * n_sub,) + x.shape[2:]), recs)
    iters, flags, failed, log, qpos, qvel = precs
    return Rollout(steps, PlanRecord(iters, flags, failed, log, qpos, qvel))


def rollout_batch(fn, chunk: int | None = None):
    """``fn(*args)`` over a leading batch axis of every argument: one ``vmap`` on
    accelerators, one environment after the other on the CPU (``batching.MJX_CPU_CHUNK``:
    batched LAPACK there is the deadlock of :mod:`jaxdmpc.batching`). ``chunk`` overrides the
    choice."""
    if chunk is None:
        chunk = batching.default_chunk(cpu_chunk=batching.MJX_CPU_CHUNK)
    mapped = batching.chunked_vmap(lambda args: fn(*args), chunk)
    return lambda *args: mapped(args)
