"""The iCub humanoid as a MuJoCo / MJX model: 32 torque-driven joints on a free-floating base.

The model is the URDF shipped by the ``icub-models`` package (``iCubGazeboV2_5`` by default),
imported through :class:`mujoco.MjSpec` and then edited for a balance study with MJX:

* **Free-floating base.** MuJoCo's URDF importer welds the root link to the world; a free joint
  ``FREE_JOINT`` is added to ``root_link`` instead, so ``nq = 7 + 32 = 39`` and
  ``nv = 6 + 32 = 38`` (qpos = [base position (m), base quaternion (w, x, y, z), 32 joint
  angles (rad)]). Total mass ≈ 33.06 kg.
* **Torque actuation.** One ``motor`` actuator per hinge joint, named after the joint, with
  ``ctrl`` in N·m and ``ctrlrange = ±effort`` from the URDF ``<limit effort=...>``
  (``DEFAULT_EFFORT`` where the URDF gives none or a placeholder, see below). The joint
  torque is ``τ = clip(ctrl, ±effort)`` (gain 1, no bias).
* **Contacts.** Only the two sole boxes (``SOLE_GEOMS``, half-size ``SOLE_HALF_SIZE`` m, the
  URDF's ``<collision>`` of ``*_foot``, fused into the ``*_ankle_2`` bodies at compile time)
  collide, and only with the floor plane ``FLOOR_GEOM``: soles have ``contype = 1,
  conaffinity = 2``, the floor ``contype = 2, conaffinity = 1``, so sole-floor pairs pass the
  bitmask test ``(ct_a & ca_b) | (ct_b & ca_a)`` and sole-sole pairs do not. Every mesh geom
  has ``contype = conaffinity = 0`` and ``group = 1``: it is drawn, never collided (mesh-mesh
  collisions are far too costly for MJX). A box-plane contact yields up to 4 contact points,
  so a robot standing on both feet has 8.
* **Floor friction.** The floor's sliding friction is ``μ`` (``friction``). MuJoCo combines
  the frictions of a contact's two geoms with ``max`` and the URDF geoms default to 1, so
  the soles get ``MIN_FRICTION`` (1e-3): the effective coefficient ``max(μ, 1e-3)`` is ``μ``
  for every μ of interest.

Physics options (``opt``), chosen for MJX:

* ``integrator = Euler``: MJX's cheapest integrator; MuJoCo's Euler is semi-implicit and
  integrates joint damping implicitly, which keeps the URDF's 1 N·m·s/rad damping on light
  distal links stable at ``timestep = 2 ms``. RK4 costs 4 forward passes per step;
  ``implicitfast`` adds a factorisation for velocity-dependent actuator forces that motors do
  not have.
* ``cone = pyramidal``: MJX's default; its constraint rows are 4 per contact (condim 3) and
  the Newton solver needs no cone projection. The friction pyramid is exact on its edges and
  inscribed between them: a conservative friction limit.
* ``solver = Newton`` with ``iterations = SOLVER_ITERATIONS``, ``ls_iterations =
  LS_ITERATIONS``: Newton converges in a few iterations on 8 contacts; MJX runs a fixed
  iteration count under ``jit`` (early exit through ``while_loop`` costs the same on a batch),
  so the counts are small, as in mujoco_playground's locomotion envs.
* ``jacobian = dense``: nv = 38 is small; dense is what MJX uses, and setting it for the C
  model too makes the C reference use the same constraint algebra.

The base link ``root_link`` is the iCub's waist (pelvis): pushes are applied to
``WAIST_BODY`` (``xfrc_applied``, which acts at the body's own centre of mass, ``xipos``:
about 4 cm behind and 2 cm above the whole robot's CoM at the standing pose, so a push also
pitches the robot), and the site ``WAIST_SITE`` marks the body's origin. The iCub's
``root_link`` frame has **x pointing backwards**, y to the robot's right, z up; the standing
pose keeps that orientation, so "forward" is world -x.

Two practical notes for MJX callers. MJX's own code broadcasts implicitly, so under the
package's strict ``jax_numpy_rank_promotion="raise"`` trace ``mjx.step`` inside
``with jax.numpy_rank_promotion("allow"):``. On the CPU, never ``vmap`` ``mjx.step`` over more
than 16 instances (:mod:`jaxdmpc.batching`: batch 64 deadlocks in the batched Cholesky);
chunk larger batches with ``lax.map`` over ``vmap``-ed chunks of at most 16.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
import weakref
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from ..errors import ConfigError, JaxdmpcError

if TYPE_CHECKING:  # mjx pulls in jax; keep it out of the import of this module's constants
    from mujoco import mjx

DEFAULT_ROBOT = "iCubGazeboV2_5"
FREE_JOINT = "floating_base"
WAIST_BODY = "root_link"
WAIST_SITE = "waist"
TORSO_BODY = "chest"  # the body the three torso joints (pitch, roll, yaw) carry
FLOOR_GEOM = "floor"
SOLE_GEOMS = ("l_sole_box", "r_sole_box")
FOOT_BODIES = ("l_ankle_2", "r_ankle_2")  # bodies that carry the soles after static fusion
_SOLE_SOURCE_BODIES = ("l_foot", "r_foot")  # URDF links whose <collision> box is the sole
SOLE_HALF_SIZE = (0.08, 0.036, 0.0005)  # m, as the URDF gives it (full size 0.16 x 0.072 x 0.001)

# The Gazebo URDFs give leg joints their motor limits (37 and 55.5 N·m) but put a placeholder
# effort of 50000 N·m on the torso, neck and arms; an effort missing, zero or at least
# PLACEHOLDER_EFFORT becomes DEFAULT_EFFORT, the size of the legs' limit (not a data-sheet
# value: a torque budget that a whole-body controller can use for the upper body).
DEFAULT_EFFORT = 40.0  # N·m
PLACEHOLDER_EFFORT = 1000.0  # N·m
MIN_FRICTION = 1e-3  # sliding friction of the soles: max(μ_floor, MIN_FRICTION) = μ_floor
TORSIONAL_FRICTION = 0.005  # MuJoCo's defaults, kept for the floor (condim 3 ignores them)
ROLLING_FRICTION = 0.0001
SOLVER_ITERATIONS = 4
LS_ITERATIONS = 8
KNEE_BEND = 0.3  # rad, knee flexion of the standing pose (hip and ankle take half each)
SOLE_PENETRATION = 2e-4  # m, initial sole depth: about the settled depth under the robot's weight
# Arm joints of the standing pose (rad): the zero pose puts the elbows and shoulder rolls on
# their lower limits (elbow range [0.26, 1.85], shoulder roll [0, 2.81]); these keep the arms
# off the limits and away from the hips.
STANDING_ARM_JOINTS = {"shoulder_roll": 0.25, "elbow": 0.5}

# Contact bitmasks: soles collide with the floor only.
_SOLE_CONTYPE, _SOLE_CONAFFINITY = 1, 2
_FLOOR_CONTYPE, _FLOOR_CONAFFINITY = 2, 1
_VISUAL_GROUP = 1

# build_icub's spec, kept so that save_mjcf can write the XML of a model without reloading it.
_SPECS: weakref.WeakKeyDictionary[mujoco.MjModel, mujoco.MjSpec] = weakref.WeakKeyDictionary()


@dataclasses.dataclass(frozen=True)
class ICubConfig:
    """Settings of :func:`build_icub` and :func:`standing_qpos`.

    ``build_icub(c.robot, friction=c.friction, timestep=c.timestep)`` and
    ``standing_qpos(model, c.knee_bend)`` take them field by field.

    Attributes:
      robot: one of :func:`available_robots`.
      friction: sliding friction μ of the floor (dimensionless, > 0).
      timestep: physics step (s).
      knee_bend: knee flexion of the standing pose (rad, ≥ 0).
    """

    robot: str = DEFAULT_ROBOT
    friction: float = 0.5
    timestep: float = 0.002
    knee_bend: float = KNEE_BEND


def default_config() -> ICubConfig:
    """The paper's setting: μ = 0.5, 2 ms physics step, slightly bent knees."""
    return ICubConfig()


def available_robots() -> tuple[str, ...]:
    """Names accepted by :func:`build_icub` (``icub_models.get_robot_names()``, sorted)."""
    import icub_models

    return tuple(sorted(icub_models.get_robot_names()))


def _urdf_text(robot: str) -> str:
    """The robot's URDF with ``package://iCub/`` resolved to the package's share/iCub folder."""
    import icub_models

    robots = available_robots()
    if robot not in robots:
        raise ConfigError("robot", robot, f"one of {', '.join(robots)}")
    urdf = icub_models.get_model_file(robot)
    share_icub = urdf.parents[2]  # .../share/iCub/robots/<robot>/model.urdf -> .../share/iCub
    return urdf.read_text().replace("package://iCub/", f"{share_icub}{os.sep}")


def build_icub_spec(
    robot: str = DEFAULT_ROBOT, *, friction: float = 0.5, timestep: float = 0.002
) -> mujoco.MjSpec:
    """The edited :class:`mujoco.MjSpec` behind :func:`build_icub` (see the module docstring)."""
    if not friction > 0:
        raise ConfigError("friction", friction, "a sliding friction coefficient > 0")
    if not timestep > 0:
        raise ConfigError("timestep", timestep, "a physics step > 0 s")
    spec = mujoco.MjSpec.from_string(_urdf_text(robot))
    spec.modelname = f"icub_{robot}"
    # The URDF importer already dropped <visual>; the <collision> meshes (the same STL files
    # as the visuals, except the sole plates) are what is drawn, and compiling with
    # discardvisual would drop them too once they stop colliding.
    spec.compiler.discardvisual = False

    root = spec.body(WAIST_BODY)
    root.add_freejoint(name=FREE_JOINT)
    root.add_site(name=WAIST_SITE, pos=[0.0, 0.0, 0.0], size=[0.01, 0.01, 0.01])

    for geom in spec.geoms:
        if geom.type == mujoco.mjtGeom.mjGEOM_MESH:
            geom.contype, geom.conaffinity, geom.group = 0, 0, _VISUAL_GROUP
    for body_name, geom_name in zip(_SOLE_SOURCE_BODIES, SOLE_GEOMS, strict=True):
        boxes = [g for g in spec.body(body_name).geoms if g.type == mujoco.mjtGeom.mjGEOM_BOX]
        if len(boxes) != 1:
            raise JaxdmpcError(f"{robot}: expected one sole box in {body_name}, got {len(boxes)}")
        sole = boxes[0]
        sole.name = geom_name
        sole.contype, sole.conaffinity, sole.condim = _SOLE_CONTYPE, _SOLE_CONAFFINITY, 3
        sole.friction = [MIN_FRICTION, MIN_FRICTION, MIN_FRICTION]
        sole.rgba = [0.2, 0.2, 0.8, 0.5]
    stray = [
        g.name or f"#{i}"
        for i, g in enumerate(spec.geoms)
        if (g.contype or g.conaffinity) and g.name not in SOLE_GEOMS
    ]
    if stray:
        raise JaxdmpcError(f"{robot}: collision geoms besides the soles: {stray}")

    spec.worldbody.add_geom(
        name=FLOOR_GEOM,
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[0.0, 0.0, 0.05],  # zero half-sizes: an infinite plane
        friction=[friction, TORSIONAL_FRICTION, ROLLING_FRICTION],
        contype=_FLOOR_CONTYPE,
        conaffinity=_FLOOR_CONAFFINITY,
        condim=3,
        rgba=[0.6, 0.6, 0.55, 1.0],
    )
    spec.worldbody.add_light(pos=[0.0, 0.0, 3.0], dir=[0.0, 0.0, -1.0])

    for joint in spec.joints:
        if joint.type != mujoco.mjtJoint.mjJNT_HINGE:
            continue
        effort = float(np.max(np.abs(joint.actfrcrange)))  # the importer's <limit effort>
        if not 0 < effort < PLACEHOLDER_EFFORT:
            effort = DEFAULT_EFFORT
        joint.actfrcrange = [-effort, effort]
        spec.add_actuator(
            name=joint.name,
            target=joint.name,
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE,
            ctrlrange=[-effort, effort],
            gainprm=[1.0] + [0.0] * 9,
            biastype=mujoco.mjtBias.mjBIAS_NONE,
        )

    opt = spec.option
    opt.timestep = timestep
    opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
    opt.iterations = SOLVER_ITERATIONS
    opt.ls_iterations = LS_ITERATIONS
    return spec


def build_icub(
    robot: str = DEFAULT_ROBOT, *, friction: float = 0.5, timestep: float = 0.002
) -> mujoco.MjModel:
    """Compiles the iCub for MJX: free base, 32 torque motors, sole-floor contacts only.

    Args:
      robot: an ``icub-models`` robot name (:func:`available_robots`).
      friction: sliding friction μ of the floor (the effective sole-floor coefficient).
      timestep: physics step (s).

    Returns:
      the compiled model (nq = 39, nv = 38, nu = 32 for the iCubGazeboV2_5).

    Raises:
      ConfigError: for an unknown robot or a non-positive friction or timestep.
    """
    spec = build_icub_spec(robot, friction=friction, timestep=timestep)
    model = spec.compile()
    _SPECS[model] = spec
    return model


def save_mjcf(model: mujoco.MjModel, path: str | os.PathLike[str]) -> None:
    """Writes ``model`` as MJCF XML (for ``python -m mujoco.viewer --mjcf=path``).

    A model from :func:`build_icub` is written from its spec, with the model's current
    numeric values copied back first (so an edited floor friction is kept). Any other model
    is written with ``mujoco.mj_saveLastXML``, which is valid only if it was the last model
    loaded from XML. Mesh files are referenced by absolute path into the icub-models package.
    """
    spec = _SPECS.get(model)
    if spec is None:
        mujoco.mj_saveLastXML(os.fspath(path), model)
        return
    spec = spec.copy()
    try:
        spec.copy_back(model)
    except (ValueError, RuntimeError) as err:  # the spec as built is still a valid model
        warnings.warn(f"save_mjcf: writes the model as built, edits are lost ({err})", stacklevel=2)
    with open(path, "w", encoding="utf-8") as f:
        f.write(spec.to_xml())


def standing_qpos(model: mujoco.MjModel, knee_bend: float = KNEE_BEND) -> np.ndarray:
    """A standing configuration: base upright, knees bent, arms relaxed, soles on the floor.

    The knee flexes by ``knee_bend`` (rad); hip pitch and ankle pitch take ``knee_bend / 2``
    each, in the signs that keep the thigh-shank-foot chain's total pitch zero, so the soles
    stay parallel to the upright base. The base height is then chosen so that the lowest
    corner of the soles is ``SOLE_PENETRATION`` below z = 0: about the depth the soles settle
    at under the robot's weight (≈ 0.17 mm measured with MuJoCo's default solref), so the 8
    sole contacts exist from the first step and the robot does not drop onto the floor.

    Returns:
      qpos, shape (model.nq,), float64.
    """
    if not knee_bend >= 0:
        raise ConfigError("knee_bend", knee_bend, "a knee flexion >= 0 rad")
    qpos = model.qpos0.copy()
    qpos[0:7] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    half = 0.5 * knee_bend
    # Axes in the iCub's root frame: hip pitch and knee about +y, ankle pitch about -y; the
    # knee's range is [-2.16, 0.07] rad, so flexion is negative.
    for side in ("l", "r"):
        for joint, angle in ((f"{side}_hip_pitch", half), (f"{side}_knee", -knee_bend)):
            qpos[model.joint(joint).qposadr[0]] = angle
        qpos[model.joint(f"{side}_ankle_pitch").qposadr[0]] = -half
        for joint, angle in STANDING_ARM_JOINTS.items():
            qpos[model.joint(f"{side}_{joint}").qposadr[0]] = angle
    hinges = np.flatnonzero(model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
    adr = model.jnt_qposadr[hinges]
    limited = model.jnt_limited[hinges].astype(bool)
    lo, hi = model.jnt_range[hinges].T
    qpos[adr[limited]] = np.clip(qpos[adr[limited]], lo[limited], hi[limited])
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    lowest = np.inf
    for name in SOLE_GEOMS:
        gid = model.geom(name).id
        pts = (
            data.geom_xpos[gid]
            + (corners * model.geom_size[gid]) @ data.geom_xmat[gid].reshape(3, 3).T
        )
        lowest = min(lowest, float(pts[:, 2].min()))
    qpos[2] -= lowest + SOLE_PENETRATION
    return qpos


def floor_geom_id(model: mujoco.MjModel | mjx.Model) -> int:
    """Index of ``FLOOR_GEOM`` in a MuJoCo or MJX model."""
    from mujoco import mjx

    gid = mjx.name2id(model, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM)
    if gid < 0:
        raise JaxdmpcError(f"the model has no geom named {FLOOR_GEOM!r}: not from build_icub?")
    return gid


def friction_batch(mjx_model: mjx.Model, mus: Any) -> tuple[mjx.Model, mjx.Model]:
    """A batch of models that differ only in the floor's sliding friction μ.

    mujoco_playground's domain-randomisation form: ``geom_friction`` gets a leading batch
    axis, every other field stays shared, and ``in_axes`` says so, so that

        jax.vmap(mjx.step, in_axes=(in_axes, 0))(batched_model, batched_data)

    steps one robot per μ without recompiling for each value. On the CPU keep each vmapped
    batch at 16 or fewer (see the module docstring).

    Args:
      mjx_model: an ``mjx.put_model`` of a :func:`build_icub` model.
      mus: floor sliding frictions, shape (batch,).

    Returns:
      ``(batched_model, in_axes)``: ``batched_model.geom_friction`` has shape
      (batch, ngeom, 3); ``in_axes`` is an ``mjx.Model`` of ``None`` except
      ``geom_friction = 0``.
    """
    import jax
    import jax.numpy as jnp

    mus = jnp.asarray(mus, dtype=mjx_model.geom_friction.dtype)
    if mus.ndim != 1:
        raise ConfigError("mus", mus.shape, "a 1-D array of floor frictions, shape (batch,)")
    gid = floor_geom_id(mjx_model)
    friction = jnp.broadcast_to(
        mjx_model.geom_friction, (mus.shape[0], *mjx_model.geom_friction.shape)
    )
    friction = friction.at[:, gid, 0].set(mus)
    batched = mjx_model.tree_replace({"geom_friction": friction})
    in_axes = jax.tree_util.tree_map(lambda _: None, mjx_model)
    in_axes = in_axes.tree_replace({"geom_friction": 0})
    return batched, in_axes
