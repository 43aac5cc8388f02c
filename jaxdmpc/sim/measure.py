r"""What the controllers measure on the MJX iCub: CoM, feet, torso, dynamics, contact forces.

Everything here reads an ``mjx.Data`` on which ``fwd_position`` and ``fwd_velocity`` ran for
the current (q, q̇) (see :func:`jaxdmpc.sim.closed_loop.physics_step`), and is a pure JAX
function of it, ``vmap``-able over environments.

Jacobians follow MuJoCo's ``mj_jac`` / ``mj_jacDot`` (and MJX's ``support.jac`` /
``support.jac_dot``): for a point p on body b,

.. math::

    J_p = \big[\,\mathrm{cdof}_{lin} + \mathrm{cdof}_{ang}\times(p - c_{root})\,\big]\,
          \mathbb{1}[\text{dof is an ancestor of } b],\qquad
    J_r = \mathrm{cdof}_{ang}\,\mathbb{1}[\cdot],                                  \tag{M1}

with the same expression in ``cdof_dot`` (and the body's spatial velocity) for
:math:`\dot J\dot q`. MJX computes the ancestor mask by a scan over the body tree on every
call; here it is a static numpy table built once per model (:class:`RobotIndex`), so that all
the bodies' Jacobians (for the CoM) come from one broadcast expression.

* CoM (M2): :math:`c = \sum_b m_b x_b / M`, :math:`J_c = \sum_b m_b J_p(x_b, b) / M`,
  :math:`\dot J_c \dot q` likewise, with :math:`x_b` the body CoM ``xipos``.
* Feet: the sole-box centre (geom ``*_sole_box``) and the orientation of the ankle body that
  carries it; 6-D Jacobian rows (linear; angular), world frame.
* Torso: the ``chest`` body orientation; its angular Jacobian.
* Dynamics: :math:`M(q)\ddot q + h = S^\top\tau + J^\top f`, with
  :math:`h = ` ``qfrc_bias`` :math:`-` ``qfrc_passive`` (Coriolis, gravity, joint damping),
  and M the inertia *of the integrator*: MuJoCo's Euler step integrates joint damping D
  implicitly, its acceleration is :math:`(M + \Delta t D)^{-1}` times the forces, so
  ``measure`` returns :math:`M + \Delta t\,\mathrm{diag}(D)` (``RobotIndex.implicit_damping``;
  zero for other integrators or with ``eulerdamp`` disabled). With the bare M the whole-body
  controller's joint accelerations came out 24 % short on the neck yaw (M_ii = 6.4e-3 kg m^2,
  dt D / M_ii = 0.31) and 28 % on the wrists (measured against MuJoCo C's step).
* Contact forces: MuJoCo's pyramidal-cone rows decoded per contact (4 rows for condim 3:
  :math:`f_n = \sum_i p_i`, :math:`f_{t,j} = (p_{2j} - p_{2j+1})\mu_j`) and rotated to the
  world; per foot the total force and the CoP on the floor, and for the whole robot the CoP
  and the required friction :math:`\nu = \lVert F_{xy}\rVert / F_z` (Fig. 12).

  Under a friction cone every contact force obeys :math:`|f_{t,1}| + |f_{t,2}| \le \mu f_n`,
  so the measured :math:`\nu` never exceeds the floor's :math:`\mu` (it is the friction the
  contact *uses*, bounded by what the floor offers) and cannot show a slip by itself. A slip
  is read from the pyramid instead: per foot, its *friction use*
  :math:`\sum_c (|p_0 - p_1| + |p_2 - p_3|) / \sum_c \sum_i p_i \in [0, 1]`, which is 1
  exactly when every contact force of the sole lies on the surface of its pyramid (one row
  of each pair at zero force: the contact slides). On a 10 kg box on a plane (mu = 0.5, MuJoCo C,
  1 s of a horizontal push at the box's CoM): sticking at 0.3 m g, use 0.600; at 0.49 m g,
  median 0.983 (4.7 mm of soft-contact creep); sliding at 0.6 m g (491 mm), 1.0000 at every
  step; along the diagonal (the pyramid's narrow direction, sliding from mu / sqrt 2), 0.849
  at 0.3 m g and 1.0000 sliding at 0.4 m g.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import mujoco
import numpy as np

from ..linalg import true_float32
from ..metrics import LOADED_FORCE
from . import icub

CONTACT_FORCE_MIN = LOADED_FORCE  # N: a foot with less normal force than this is "not in contact"


@dataclasses.dataclass(frozen=True)
class RobotIndex:
    """Static indices of an iCub model (numpy, built once from the ``MjModel``).

    Attributes:
      nv, nu: velocity and actuator dimensions.
      ancestors: shape=(nbody, nv) bool, dof j moves body b.
      body_mass: shape=(nbody,) kg; total_mass: kg.
      foot_bodies: shape=(2,) body ids (left, right); sole_geoms: shape=(2,) geom ids.
      torso_body: the ``chest`` body id. waist_body: ``root_link`` id.
      actuated_dofs: shape=(nu,) dof index of each actuator's joint; actuated_qpos: its
        qpos index.
      torque_limit: shape=(nu,) N·m, the actuators' ctrlrange.
      quat_dofs: shape=(nv,) bool, the free joint's rotational dofs (MuJoCo's quaternion case
        of ``mj_jacDot``).
      implicit_damping: shape=(nv,) timestep * dof_damping where the integrator treats joint
        damping implicitly (Euler without ``eulerdamp`` disabled), else zeros.
    """

    nv: int
    nu: int
    ancestors: np.ndarray
    body_mass: np.ndarray
    total_mass: float
    foot_bodies: np.ndarray
    sole_geoms: np.ndarray
    torso_body: int
    waist_body: int
    actuated_dofs: np.ndarray
    actuated_qpos: np.ndarray
    torque_limit: np.ndarray
    quat_dofs: np.ndarray
    dof_bodyid: np.ndarray
    body_rootid: np.ndarray
    implicit_damping: np.ndarray

    def __hash__(self):  # static argument of jitted functions: identity is enough
        return id(self)

    def __eq__(self, other):
        return self is other


def robot_index(model: mujoco.MjModel) -> RobotIndex:
    """The :class:`RobotIndex` of a :func:`jaxdmpc.sim.icub.build_icub` model."""
    if model.opt.cone != mujoco.mjtCone.mjCONE_PYRAMIDAL:
        raise ValueError(
            f"robot_index: model.opt.cone = {mujoco.mjtCone(model.opt.cone).name}; the contact "
            "decoding of measure reads pyramid rows: allowed mjCONE_PYRAMIDAL (build_icub's)"
        )
    nb, nv = model.nbody, model.nv
    anc = np.zeros((nb, nv), bool)
    for b in range(nb):
        chain, x = set(), b
        while x > 0:
            chain.add(x)
            x = model.body_parentid[x]
        anc[b] = np.isin(model.dof_bodyid, list(chain))
    jnt = model.dof_jntid
    is_free = model.jnt_type[jnt] == mujoco.mjtJoint.mjJNT_FREE
    quat = is_free & (np.arange(nv) >= model.jnt_dofadr[jnt] + 3)
    act_jnt = model.actuator_trnid[:, 0]
    return RobotIndex(
        nv=nv,
        nu=model.nu,
        ancestors=anc,
        body_mass=model.body_mass.copy(),
        total_mass=float(model.body_mass.sum()),
        foot_bodies=np.asarray([model.body(b).id for b in icub.FOOT_BODIES]),
        sole_geoms=np.asarray([model.geom(g).id for g in icub.SOLE_GEOMS]),
        torso_body=model.body(icub.TORSO_BODY).id,
        waist_body=model.body(icub.WAIST_BODY).id,
        actuated_dofs=model.jnt_dofadr[act_jnt].copy(),
        actuated_qpos=model.jnt_qposadr[act_jnt].copy(),
        torque_limit=model.actuator_ctrlrange[:, 1].copy(),
        quat_dofs=quat,
        dof_bodyid=model.dof_bodyid.copy(),
        body_rootid=model.body_rootid.copy(),
        implicit_damping=implicit_damping(model),
    )


def implicit_damping(model: mujoco.MjModel) -> np.ndarray:
    """timestep * dof_damping, shape=(nv,), where MuJoCo's step integrates damping implicitly
    (Euler unless ``eulerdamp`` is disabled, ``implicit``, ``implicitfast``); zeros for RK4."""
    it = mujoco.mjtIntegrator
    integ = model.opt.integrator
    euler = integ == it.mjINT_EULER
    off = model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    if integ == it.mjINT_RK4 or (euler and off):
        return np.zeros(model.nv)
    return model.opt.timestep * model.dof_damping.copy()


class Measurement(NamedTuple):
    r"""Measured quantities of one robot (world frame; shapes for nv = 38).

    com: (3, 3) CoM (position, velocity, acceleration), m, m/s, m/s².
    J_com: (3, nv); dJdq_com: (3,) :math:`\dot J_c \dot q`.
    foot_pos: (2, 3) sole centres (left, right); foot_rot: (2, 3, 3); foot_vel: (2, 6)
    (linear; angular); J_foot: (2, 6, nv); dJdq_foot: (2, 6).
    torso_rot: (3, 3); torso_omega: (3,); J_torso: (3, nv); dJdq_torso: (3,).
    M: (nv, nv) joint-space inertia of the integrator, M + dt diag(D) under Euler (module
    note); h: (nv,) bias minus passive forces.
    q: (nv + 1,) qpos; qd: (nv,) qvel.
    foot_force: (2, 3) total contact force on each sole, N (world); in_contact: (2,) bool.
    cop: (2,) CoP of the whole contact, m (the CoM's ground projection when airborne); nu: ()
    required friction (0 when airborne); fz: () total normal force, N.
    friction_use: (2,) each sole's friction use in [0, 1] (module note; 1: the sole slides;
    0 for a sole out of contact).
    """

    com: jnp.ndarray
    J_com: jnp.ndarray
    dJdq_com: jnp.ndarray
    foot_pos: jnp.ndarray
    foot_rot: jnp.ndarray
    foot_vel: jnp.ndarray
    J_foot: jnp.ndarray
    dJdq_foot: jnp.ndarray
    torso_rot: jnp.ndarray
    torso_omega: jnp.ndarray
    J_torso: jnp.ndarray
    dJdq_torso: jnp.ndarray
    M: jnp.ndarray
    h: jnp.ndarray
    q: jnp.ndarray
    qd: jnp.ndarray
    foot_force: jnp.ndarray
    in_contact: jnp.ndarray
    cop: jnp.ndarray
    nu: jnp.ndarray
    fz: jnp.ndarray
    friction_use: jnp.ndarray


def point_jacobians(idx: RobotIndex, d, points, bodies):
    """(M1) for P points: (J_p (P, 3, nv), J_r (P, 3, nv), dJ_p q̇ (P, 3), dJ_r q̇ (P, 3)).

    Args:
      idx: the model's :class:`RobotIndex`; d: an ``mjx.Data`` after ``fwd_velocity``.
      points: shape=(P, 3) world points; bodies: static int array (P,) of their bodies.
    """
    bodies = np.asarray(bodies)
    mask = jnp.asarray(idx.ancestors[bodies], d.cdof.dtype)  # (P, nv)
    root = d.subtree_com[idx.body_rootid[bodies]]
    off = points - root  # (P, 3)
    ang, lin = d.cdof[:, :3], d.cdof[:, 3:]  # (nv, 3)
    jp = lin[None] + jnp.cross(ang[None], off[:, None, :])  # (P, nv, 3)
    jp = jp * mask[..., None]
    jr = ang[None] * mask[..., None]
    # mj_jacDot: cdof_dot, with the free joint's rotational dofs differentiated with the
    # current body velocity; the point's velocity term cdof x v_point.
    cvel = d.cvel[bodies]  # (P, 6)
    pvel = cvel[:, 3:] - jnp.cross(off, cvel[:, :3])  # (P, 3)
    cdd = d.cdof_dot
    dof_cvel = d.cvel[idx.dof_bodyid]  # (nv, 6)
    quat = jnp.asarray(idx.quat_dofs)[:, None]
    # motion cross product cvel x cdof (MuJoCo's mju_crossMotion)
    w, v = dof_cvel[:, :3], dof_cvel[:, 3:]
    cross_ang = jnp.cross(w, ang)
    cross_lin = jnp.cross(w, lin) + jnp.cross(v, ang)
    cdd = jnp.where(quat, jnp.concatenate([cross_ang, cross_lin], -1), cdd)
    dang, dlin = cdd[:, :3], cdd[:, 3:]
    jpd = dlin[None] + jnp.cross(dang[None], off[:, None, :]) + jnp.cross(ang[None], pvel[:, None])
    jpd = jpd * mask[..., None]
    jrd = dang[None] * mask[..., None]
    qd = d.qvel
    return (
        jnp.swapaxes(jp, 1, 2),
        jnp.swapaxes(jr, 1, 2),
        jnp.einsum("pvk,v->pk", jpd, qd),
        jnp.einsum("pvk,v->pk", jrd, qd),
    )


def _pyramid_rows(d):
    """(the four pyramid-edge forces of each contact (ncon, 4), zero where inactive; the
    contacts)."""
    c = d._impl.contact
    efc = np.asarray(c.efc_address)
    if efc.size == 0:
        return jnp.zeros((0, 4), d.qvel.dtype), c
    if not np.all(np.asarray(c.dim) == 3):
        raise ValueError(
            f"contact_forces: contact dim = {sorted(set(np.asarray(c.dim).tolist()))}; "
            "every sole contact must have condim 3"
        )
    rows = d._impl.efc_force[efc[:, None] + np.arange(4)[None]]  # (ncon, 4)
    # MJX gives every contact slot fixed rows and zeroes an inactive contact's (its force is
    # 0); the mask covers MuJoCo's -1 address of a contact without rows
    return rows * jnp.asarray(efc >= 0)[:, None], c


def _foot_of(idx: RobotIndex, c):
    g = c.geom[:, 1]
    foot = jnp.where(g == idx.sole_geoms[0], 0, jnp.where(g == idx.sole_geoms[1], 1, -1))
    foot = jnp.where(c.geom[:, 0] == idx.sole_geoms[0], 0, foot)
    return jnp.where(c.geom[:, 0] == idx.sole_geoms[1], 1, foot)


def _contacts(idx: RobotIndex, d):
    """(world force (ncon, 3), position (ncon, 3), foot (ncon,), friction use (2,)): one
    decoding of the pyramid rows for :func:`contact_forces` and :func:`friction_use`."""
    rows, c = _pyramid_rows(d)
    if rows.shape[0] == 0:
        z = jnp.zeros((0, 3), d.qvel.dtype)
        return z, z, jnp.zeros((0,), jnp.int32), jnp.zeros((2,), d.qvel.dtype)
    fn = rows.sum(-1)
    ft = jnp.stack([rows[:, 0] - rows[:, 1], rows[:, 2] - rows[:, 3]], -1) * c.friction[:, :2]
    local = jnp.concatenate([fn[:, None], ft], -1)
    world = jnp.einsum("ci,cij->cj", local, c.frame)
    foot = _foot_of(idx, c)
    tang = jnp.abs(rows[:, 0] - rows[:, 1]) + jnp.abs(rows[:, 2] - rows[:, 3])
    on = jnp.stack([foot == 0, foot == 1])  # (2, ncon)
    t, n = jnp.sum(tang * on, -1), jnp.sum(fn * on, -1)
    use = jnp.where(n > 0, t / jnp.where(n > 0, n, 1.0), 0.0)
    return world, c.pos, foot, use


def contact_forces(idx: RobotIndex, d):
    """Per contact: (world force (ncon, 3), position (ncon, 3), foot (ncon,) 0 left / 1 right /
    -1 neither). Inactive contacts have zero force."""
    return _contacts(idx, d)[:3]


def friction_use(idx: RobotIndex, d) -> jnp.ndarray:
    """(2,) each sole's friction use (module note): 1 where every contact force of the sole is
    on the surface of its friction pyramid (the sole slides), 0 for a sole without contact
    force."""
    return _contacts(idx, d)[3]


def solved_contacts(idx: RobotIndex, d):
    """The contact forces of ``d``'s constraint solve with the contacts it solved on, taken
    right after ``mjx.solver.solve``: what :func:`measure` must be given (``contacts``) once
    the step has moved on (:func:`measure`'s note)."""
    return _contacts(idx, d)


@true_float32
def measure(idx: RobotIndex, d, qacc_prev, contacts=None) -> Measurement:
    r"""The :class:`Measurement` of ``d`` (after ``fwd_position`` and ``fwd_velocity``).

    ``qacc_prev`` (nv,) is the last physics step's joint acceleration, from which the CoM
    acceleration :math:`J_c\ddot q + \dot J_c\dot q` is estimated. ``contacts``: the
    :func:`solved_contacts` of the solve that gave ``d``'s forces; default ``d``'s own, which
    is right only where its contacts and forces come from one solve (after ``mjx.forward``).
    After a step (``euler`` then ``fwd_position``) they do not: ``d``'s contacts are rebuilt
    for the new pose while its forces are the last solve's, and MJX's box-plane collision
    may put the sole's corners in other contact slots after a tilt (its manifold starts
    from the first corner inside the skin), so a slot's force would be read at another
    corner: the CoP then jumped by up to 46 mm in one step under a push (review,
    2026-12-21). Sums per sole (foot forces, nu, friction use) are the same either way.
    """
    nb = idx.body_mass.shape[0]
    bodies = np.arange(1, nb)
    mass = jnp.asarray(idx.body_mass[1:], d.qvel.dtype)
    jp, _, jpd, _ = point_jacobians(idx, d, d.xipos[1:], bodies)
    M_tot = idx.total_mass
    com = jnp.einsum("b,bk->k", mass, d.xipos[1:]) / M_tot
    J_com = jnp.einsum("b,bkv->kv", mass, jp) / M_tot
    dJdq_com = jnp.einsum("b,bk->k", mass, jpd) / M_tot
    qd = d.qvel
    com_state = jnp.stack([com, J_com @ qd, J_com @ qacc_prev + dJdq_com])

    fb = idx.foot_bodies
    fpos = d.geom_xpos[idx.sole_geoms]
    fjp, fjr, fjpd, fjrd = point_jacobians(idx, d, fpos, fb)
    J_foot = jnp.concatenate([fjp, fjr], axis=1)  # (2, 6, nv)
    dJdq_foot = jnp.concatenate([fjpd, fjrd], axis=1)
    tb = np.asarray([idx.torso_body])
    _, tjr, _, tjrd = point_jacobians(idx, d, d.xpos[tb], tb)

    M = d._impl.M
    if M.ndim != 2:
        raise ValueError("measure: needs the dense mass matrix (build_icub sets jacobian=dense)")
    # the inertia the Euler step integrates with (see the module note)
    M = M + jnp.diag(jnp.asarray(idx.implicit_damping, M.dtype))
    h = d.qfrc_bias - d.qfrc_passive

    force, pos, foot, use = _contacts(idx, d) if contacts is None else contacts
    foot_force = jnp.stack([jnp.sum(force * (foot == i)[:, None], 0) for i in range(2)])
    fz_c = force[:, 2]
    fz = jnp.sum(fz_c)
    safe = jnp.maximum(fz, 1e-6)
    cop = jnp.einsum("c,ck->k", fz_c, pos[:, :2]) / safe
    # Airborne (no foot in contact): the CoP is undefined; report the CoM's ground projection
    # and nu = 0, and let the fall detector of the closed loop flag the rollout.
    airborne = fz <= CONTACT_FORCE_MIN
    cop = jnp.where(airborne, com[:2], cop)
    nu = jnp.where(airborne, 0.0, jnp.linalg.norm(jnp.sum(force[:, :2], 0)) / safe)
    return Measurement(
        com=com_state,
        J_com=J_com,
        dJdq_com=dJdq_com,
        foot_pos=fpos,
        foot_rot=d.xmat[fb],
        foot_vel=jnp.einsum("fkv,v->fk", J_foot, qd),
        J_foot=J_foot,
        dJdq_foot=dJdq_foot,
        torso_rot=d.xmat[idx.torso_body],
        torso_omega=tjr[0] @ qd,
        J_torso=tjr[0],
        dJdq_torso=tjrd[0],
        M=M,
        h=h,
        q=d.qpos,
        qd=qd,
        foot_force=foot_force,
        in_contact=foot_force[:, 2] > CONTACT_FORCE_MIN,
        cop=cop,
        nu=nu,
        fz=fz,
        friction_use=use,
    )
