"""The MJX iCub closed loop: measurement vs MuJoCo C, the whole-body QP vs quadprog, standing,
push rejection and walking under each framework, NaN safe modes, a 64-environment CPU batch.

All scenarios of a planner share one compiled rollout (same duration, so same shapes): the
compile (~30 s a planner on the 2-core CPU) is paid once per planner.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from jaxdmpc import gait, wbc
from jaxdmpc.baselines import zmp_preview
from jaxdmpc.benchmarks.states import rollout_wbc_inputs
from jaxdmpc.config import Push
from jaxdmpc.metrics import closed_loop_metrics
from jaxdmpc.problem import DMPCConfig, default_weights
from jaxdmpc.sim import closed_loop as cl
from jaxdmpc.sim import measure

DURATION = 2.4  # s, every scenario below (one compile per planner)
Z_C = 0.53
PLANNERS = cl.PLANNERS  # dmpc, zmp_preview, linear_mpc, constrained_mpc
# Jacobians in float32 MJX against MuJoCo C in float64: entries are O(1) m/rad, float32
# accumulates ~1e-6 relative over the 33 bodies; 1e-4 leaves a margin.
JAC_TOL = 1e-4
# M and h (measure) in float32 against MuJoCo C in float64, at the random state below: M's
# entries to 1e-4 of their scale sqrt(M_ii M_jj) (measured 5e-6; the damping term dt D is
# 0.31 of M_ii on the neck yaw), h to 1e-4 relative plus 1e-4 N (N m) (measured 3e-5 N on
# the base's 327 N, at most 0.7 % of the tolerance; the damping force is up to 1.1 N m).
DYN_TOL = 1e-4
# QP: float32 interior point (12 iterations) against quadprog's float64 active set, on
# variables scaled to O(1): 2e-3 absolute (measured 1e-5 standing, a few 1e-4 in swing).
QP_TOL = 2e-3
# Joint accelerations of the QP against quadprog's, relative to the largest of them (1.2-3
# rad/s^2 here; qdd is not scaled to O(1)): measured 5.3e-5 (2e-3 absolute would have let
# a zero answer pass on 21-37 % of the entries, this on 3-8 %, all below 3e-3 rad/s^2).
QDD_TOL = 1e-3
# Corner forces are fixed only by their regulariser (w_force / w_com = 1e-3 in the scaled
# cost) once the wrench is: a stationarity residual of 1e-5 moves them by up to ~1e-2 of
# F0 = Mg/8 = 40.5 N. 3e-2 F0 = 1.2 N.
FORCE_TOL = 3e-2
# CoM of the ADMM QP's two-step walk against the interior point's, m: both solve the same
# QPs to ~1e-4 of quadprog's accelerations; measured 1.4e-5 (2026-12-17), margin 14
ADMM_WALK_TOL = 2e-4
# CoM of the DMPC walk with dmpc.kernel = "fused" against "xla", m: the two solves agree to
# 1e-3 relative (tests/test_fused.py) and the closed loop damps the difference; measured
# 3.5e-6 m, mean DMPC iterations 6.76 against 6.80 (2026-12-18, 2-core CPU), margin 28
FUSED_WALK_TOL = 1e-4


# m: the CoP's distance outside the plan's support (the soles' convex hull) on the two-step
# walk. The CoP of contact forces is inside the hull of the loaded contact points; only a
# sole standing off its planned place moves it outside. Measured 2e-17 m for every planner
# (2026-12-21); 1 mm would be a sole slid or landed off plan by that much.
SUPPORT_TOL = 1e-3


@pytest.fixture(scope="module")
def robot():
    return cl.make_robot(cl.SimConfig(), Z_C)


def _schedule(robot, plan, pushes=()):
    return cl.make_schedule(plan, cl.SimConfig(), DMPCConfig(), robot, DURATION, pushes, 1.0)


STAND = gait.WalkPlan(step_width=0.15, n_steps=0, initial_double_support=DURATION,
                      final_double_support=0.0)  # fmt: skip
WALK = gait.WalkPlan(step_width=0.15, n_steps=2, initial_double_support=0.4,
                     final_double_support=0.4)  # fmt: skip


@functools.cache
def _rollout_fn(robot, planner, wbc_solver="nullspace", plan_after_fall=False, kernel="xla"):
    sim = cl.SimConfig(plan_after_fall=plan_after_fall)
    gains = zmp_preview.design(sim.planner_period, Z_C, 100, 1.0, 1e-6)
    return jax.jit(
        lambda w, s: cl.rollout(
            planner,
            robot,
            sim,
            wbc.WBCConfig(solver=wbc_solver),
            DMPCConfig(kernel=kernel),
            w,
            s,
            Z_C,
            zmp_gains=gains,
            keep_frames=True,
        )  # fmt: skip
    )


def _run(
    robot, planner, schedule, weights=None, wbc_solver="nullspace", plan_after_fall=False,
    kernel="xla", plan=None,
):  # fmt: skip
    """``plan``: the walk plan ``schedule`` was made from (STAND when None), whose support
    reference the metrics read (cop_outside_support_*)."""
    w = default_weights(jnp.float32) if weights is None else weights
    fn = _rollout_fn(robot, planner, wbc_solver, plan_after_fall, kernel)
    roll = jax.tree.map(np.asarray, fn(w, schedule))
    ref = gait.sample(STAND if plan is None else plan, np.arange(schedule.zmp.shape[0]) * 0.002)
    m = closed_loop_metrics(roll, np.asarray(schedule.zmp), ref, 0.002, [], Z_C)
    return roll, m


@pytest.fixture(scope="module")
def zmp_walk(robot):
    """(schedule, rollout, metrics) of the two-step walk under ZMP preview control, the
    nullspace QP: run once for the tests that read it."""
    sch = _schedule(robot, WALK)
    return (sch, *_run(robot, "zmp_preview", sch, plan=WALK))


# ----------------------------------------------------------------------------- measurement
def test_measurement_matches_mujoco_c(robot):
    """CoM, CoM Jacobian, sole Jacobians and Jdot qdot against mj_jacSubtreeCom / mj_jac /
    mj_jacDot at a random configuration and velocity."""
    m = robot.model
    rng = np.random.default_rng(0)
    d = mujoco.MjData(m)
    d.qpos[:] = robot.qpos0
    d.qpos[7:] += 0.1 * rng.standard_normal(m.nq - 7)
    d.qvel[:] = 0.5 * rng.standard_normal(m.nv)
    mujoco.mj_forward(m, d)

    @jax.jit  # one compile, not MJX's kernels dispatched op by op (98 s of the suite's time)
    def measured(dx):
        with jax.numpy_rank_promotion("allow"):
            dx = mjx.fwd_velocity(robot.mjx_model, mjx.fwd_position(robot.mjx_model, dx))
            return measure.measure(robot.idx, dx, dx.qacc)

    with jax.numpy_rank_promotion("allow"):
        meas = measured(mjx.put_data(m, d))
    jc = np.zeros((3, m.nv))
    mujoco.mj_jacSubtreeCom(m, d, jc, 0)
    np.testing.assert_allclose(meas.com[0], d.subtree_com[0], atol=JAC_TOL)
    np.testing.assert_allclose(meas.J_com, jc, atol=JAC_TOL)
    for i, g in enumerate(robot.idx.sole_geoms):
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jp, jr, d.geom_xpos[g], m.geom_bodyid[g])
        np.testing.assert_allclose(meas.J_foot[i, :3], jp, atol=JAC_TOL)
        np.testing.assert_allclose(meas.J_foot[i, 3:], jr, atol=JAC_TOL)
        jpd, jrd = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacDot(m, d, jpd, jrd, d.geom_xpos[g], m.geom_bodyid[g])
        # dJ/dt qd is a product of two float32-rounded factors at the random state's large
        # velocities: ten times the Jacobians' absolute tolerance, plus float32's 1e-3 of it
        np.testing.assert_allclose(meas.dJdq_foot[i], np.concatenate([jpd, jrd]) @ d.qvel,
                                   atol=10 * JAC_TOL, rtol=1e-3)  # fmt: skip
    # Dynamics (measure's module note): M is the Euler step's inertia M + dt diag(D), h the bias
    # minus the passive forces (joint damping at this velocity).
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER and m.dof_damping.max() > 0
    M_ref = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M_ref)
    M_ref += np.diag(m.opt.timestep * m.dof_damping)
    scale = np.sqrt(np.outer(np.diag(M_ref), np.diag(M_ref)))  # bounds |M_ij| (M is SPD)
    np.testing.assert_array_less(np.abs(np.asarray(meas.M) - M_ref), DYN_TOL * scale)
    h_ref = d.qfrc_bias - d.qfrc_passive
    np.testing.assert_allclose(meas.h, h_ref, rtol=DYN_TOL, atol=DYN_TOL)


# The closed loop's measured contact forces against MuJoCo C's solve at the same state and
# input: the same soft-contact problem (Newton converges in 1-3 iterations here), float32
# against float64 on corner forces of ~80 N: measured 3.5e-3 N at most (1.1e-5 Mg); 1e-4 Mg.
CONTACT_TOL = 1e-4
# CoP, m: the record at step k + 1 carries step k's solve, its forces at the contact points
# that solve used (measure.solved_contacts; the force sensor's one-sample delay, closed_loop's
# module note), so it is C's CoP of step k up to float32: the corner forces' 3.5e-3 N error
# over the ~324 N load, on levers of ~0.1 m, 1e-6 m; 1e-5 m.
COP_TOL = 1e-5
# ... except where a corner is about to lift off: at 9 of the two-step walk's 240 loaded
# planner instants MJX's float32 solve and C's split the last newtons between the corners
# differently (at 1.18 s, corners of 0.4 and 1.9 N in C: 0.6 N of F_z apart, 0.44 mm of CoP,
# the most measured). Read with the next step's contacts instead, 39 of the 240 were off by
# more than 1 mm, up to 79 mm (2026-12-21). At most 5 % beyond COP_TOL, none beyond 1 mm.
COP_TOL_LIFTOFF = 1e-3


def test_measured_contact_forces_match_mujoco_c(robot, zmp_walk):
    """Sole forces, total normal force, CoP and required friction nu = |F_xy| / F_z (measure's
    module note) as the walk recorded them, against mj_contactForce summed per sole in
    numpy: standing (both feet loaded), single support, and a foot touching the floor
    unloaded. The measurement at step k + 1 carries the solve of step k: C solves that step's
    state (qpos, qvel kept at each planner instant) under its torques and push."""
    sch, roll, _ = zmp_walk
    m, idx = robot.model, robot.idx
    s = roll.steps
    Mg = idx.total_mass * 9.81
    loaded = set()
    for j in (5, 30, 100, 120, 200):  # 0.05, 0.3 s standing, 1.0 s single, 1.2, 2.0 s
        k = j * cl.SimConfig().substeps
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:], d.ctrl[:] = roll.plans.qpos[j], roll.plans.qvel[j], s.tau[k]
        d.xfrc_applied[idx.waist_body, :3] = s.push[k]
        mujoco.mj_forward(m, d)
        sole = np.zeros((2, 3))
        tang, norm = np.zeros(2), np.zeros(2)
        force, pos = np.zeros((d.ncon, 3)), np.zeros((d.ncon, 3))
        for i in range(d.ncon):
            c = d.contact[i]
            f = np.zeros(6)
            mujoco.mj_contactForce(m, d, i, f)  # contact frame: normal, two tangents
            force[i], pos[i] = c.frame.reshape(3, 3).T @ f[:3], c.pos
            for foot, g in enumerate(idx.sole_geoms):
                on = g in (c.geom1, c.geom2)
                sole[foot] += force[i] * on
                tang[foot] += on * np.sum(np.abs(f[1:3]) / c.friction[:2])
                norm[foot] += on * f[0]
        use = np.where(norm > 0, tang / np.where(norm > 0, norm, 1.0), 0.0)
        np.testing.assert_allclose(sole.sum(0), force.sum(0), atol=1e-9)  # only soles touch
        fz = force[:, 2].sum()
        cop = force[:, 2] @ pos[:, :2] / fz
        nu = np.linalg.norm(force[:, :2].sum(0)) / fz
        np.testing.assert_allclose(s.foot_force[k + 1], sole, atol=CONTACT_TOL * Mg)
        np.testing.assert_allclose(s.fz[k + 1], fz, atol=CONTACT_TOL * Mg)
        np.testing.assert_allclose(s.cop[k + 1], cop, atol=COP_TOL)
        # nu's error is the tangential force's over F_z (~Mg): measured 1.4e-6
        np.testing.assert_allclose(s.nu[k + 1], nu, atol=2 * CONTACT_TOL)
        # friction use per sole, from C's contact-frame forces: sum_c (|f_t1| / mu_1 +
        # |f_t2| / mu_2) / sum_c f_n (the pyramid's L1 use), on the loaded soles: its error is
        # the forces' (CONTACT_TOL Mg) over the sole's own normal force, twice for the ratio
        on = sole[:, 2] > measure.CONTACT_FORCE_MIN
        tol = 2 * CONTACT_TOL * Mg / np.maximum(sole[:, 2], measure.CONTACT_FORCE_MIN)
        assert np.all(np.abs(s.friction_use[k + 1] - use)[on] <= tol[on]), (j, use, tol)
        assert np.all(s.friction_use[k + 1][on] < 0.999)  # none of them slides here
        loaded.add(tuple(sole[:, 2] > measure.CONTACT_FORCE_MIN))
    assert loaded >= {(True, True), (True, False), (False, True)}, loaded


def _c_cop(m, d):
    """CoP of MuJoCo C's contact forces of ``d`` (after mj_forward), and their total F_z."""
    fz, moment = 0.0, np.zeros(2)
    for i in range(d.ncon):
        f = np.zeros(6)
        mujoco.mj_contactForce(m, d, i, f)
        w = d.contact[i].frame.reshape(3, 3).T @ f[:3]
        fz += w[2]
        moment += w[2] * d.contact[i].pos[:2]
    return moment / max(fz, 1e-9), fz


def test_recorded_cop_is_the_solve_s_own_at_every_planner_instant(robot, zmp_walk):
    """The CoP recorded at step k + 1 against C's CoP of step k's state and input, at every
    planner instant with the robot loaded (not only the five steady ones above): heel
    strikes and toe-offs tilt a sole, and MJX's box-plane collision then may put its
    corners in other contact slots; the record pairs each slot's force with the point the
    solve used (measure.solved_contacts), to float32 but near a lift-off (COP_TOL_LIFTOFF)."""
    sch, roll, _ = zmp_walk
    m, idx, s = robot.model, robot.idx, roll.steps
    n_sub = cl.SimConfig().substeps
    err = []
    for j in range(roll.plans.qpos.shape[0]):
        k = j * n_sub
        if k + 1 >= s.cop.shape[0] or s.fallen[k]:
            break
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:], d.ctrl[:] = roll.plans.qpos[j], roll.plans.qvel[j], s.tau[k]
        d.xfrc_applied[idx.waist_body, :3] = s.push[k]
        mujoco.mj_forward(m, d)
        cop, fz = _c_cop(m, d)
        if fz > 0.1 * idx.total_mass * 9.81:  # loaded: the CoP is a figure the metrics read
            err.append(np.max(np.abs(s.cop[k + 1] - cop)))
    err = np.asarray(err)
    assert err.size > 0.9 * roll.plans.qpos.shape[0], err.size
    assert np.mean(err > COP_TOL) <= 0.05, np.sort(err)[-20:]
    assert err.max() < COP_TOL_LIFTOFF, (err.max(), int(np.argmax(err)))


# Friction use of a box sticking under a horizontal push p m g at its CoM on a floor of
# mu = 0.5: (|cos a| + |sin a|) p / mu (the pyramid's L1 use). Measured in float32 MJX from
# 0.2 s after the push's onset: 5.7e-5 from it along x, 1.9e-3 along the diagonal (where the
# load jumps between the box's corner contacts every few steps); 5e-3.
BOX_USE_TOL = 5e-3
BOX_XML = """<mujoco><option timestep="0.002" cone="pyramidal"/><worldbody>
<geom type="plane" size="5 5 .1" friction="0.5 0 0"/><body pos="0 0 0.05"><freejoint/>
<geom name="box" type="box" size=".1 .05 .05" mass="10" friction="0.5 0 0" condim="3"/>
</body></worldbody></mujoco>"""


def test_friction_use_says_stick_below_the_cone_and_slide_on_it():
    """measure.friction_use of a pushed box in MJX: the closed form while it sticks (along x
    and along the diagonal, the pyramid's narrow direction), >= FRICTION_SATURATED while it
    slides (and it does slide: centimetres in 0.5 s); and slipping is not ``nu > mu``: the
    sliding box's measured nu is the floor's mu, not more."""
    import types

    from jaxdmpc.metrics import FRICTION_SATURATED

    m = mujoco.MjModel.from_xml_string(BOX_XML)
    idx = types.SimpleNamespace(sole_geoms=np.asarray([m.geom("box").id, -2]))
    mx = mjx.put_model(m)
    mg = 10 * 9.81

    @jax.jit
    def pushed(f):
        d = mjx.make_data(mx).replace(qpos=jnp.asarray(m.qpos0))
        settle = lambda d, _: (mjx.step(mx, d), None)  # noqa: E731
        d, _ = jax.lax.scan(settle, d, None, 150)
        d = d.replace(xfrc_applied=d.xfrc_applied.at[1, :3].set(f))
        x0 = d.qpos[:2]

        def step(d, _):
            d = mjx.step(mx, d)
            force, _, _ = measure.contact_forces(idx, d)
            return d, (measure.friction_use(idx, d), force.sum(0))

        d, (use, f) = jax.lax.scan(step, d, None, 250)
        return use, f, jnp.linalg.norm(d.qpos[:2] - x0)

    for p, a, slides in ((0.3, 0.0, False), (0.3, 45.0, False), (0.6, 0.0, True),
                         (0.45, 45.0, True)):  # fmt: skip
        r = np.deg2rad(a)
        with jax.numpy_rank_promotion("allow"):  # MJX's own code broadcasts ranks
            use, f, moved = pushed(jnp.asarray([p * mg * np.cos(r), p * mg * np.sin(r), 0.0]))
        use, f = np.asarray(use), np.asarray(f)
        assert np.all(use[:, 1] == 0.0)  # no second "sole"
        loaded = f[:, 2] > 1.0  # a sliding box hops: some steps without contact force
        nu = np.linalg.norm(f[loaded, :2], axis=-1) / f[loaded, 2]
        if slides:
            assert np.all(use[loaded, 0] >= FRICTION_SATURATED) and moved > 0.02, (p, a, moved)
            assert np.all(nu <= 0.5 * (1 + 1e-5)), nu.max()
        else:
            expect = (abs(np.cos(r)) + abs(np.sin(r))) * p / 0.5
            assert np.all(loaded) and moved < 5e-3, (p, a, moved)
            assert np.max(np.abs(use[100:, 0] - expect)) < BOX_USE_TOL, (p, a, use[100:, 0])


def test_robot_index_refuses_an_elliptic_cone(robot):
    import copy

    m = copy.deepcopy(robot.model)
    m.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    with pytest.raises(ValueError, match="cone = mjCONE_ELLIPTIC.*mjCONE_PYRAMIDAL"):
        measure.robot_index(m)


# Arm and neck joint accelerations: planned by the whole-body QP, realised by one MuJoCo C
# Euler step of its torques. What is left (2.8 % measured, on a shoulder roll) is the base's
# and torso's acceleration, which the step's soft contacts set a little off the plan.
ARM_NECK_ACC_RTOL = 0.05


def test_wbc_joint_accelerations_are_what_the_euler_step_realises():
    """MuJoCo's Euler step integrates joint damping implicitly, (M + dt D) qdd = forces; the
    whole-body QP plans with that inertia (``RobotIndex.implicit_damping``). With the bare M
    the arms' and neck's accelerations come out 10-28 % short (dt D / M_ii = 0.31 on the
    neck yaw), which this test sees too."""
    import dataclasses

    from jaxdmpc.benchmarks.states import standing_wbc_inputs

    cfg = wbc.WBCConfig()
    robot, d0, _, tgt, posture = standing_wbc_inputs(cfg)
    m, idx = robot.model, robot.idx
    bodies = np.r_[idx.foot_bodies, idx.torso_body]  # dofs moving neither: arms and neck
    upper = idx.actuated_dofs[~idx.ancestors[bodies].any(0)[idx.actuated_dofs]]
    assert upper.size == 17
    bare = dataclasses.replace(idx, implicit_damping=np.zeros(idx.nv))
    worst = {}
    for name, ix in (("integrator", idx), ("bare", bare)):

        @jax.jit  # one compile, not the op-by-op dispatch of the whole QP (3 minutes on CI)
        def planned(d0, tgt, posture, ix=ix):
            with jax.numpy_rank_promotion("allow"):
                meas = measure.measure(ix, d0, d0.qacc)
            return wbc.solve(cfg, ix, meas, tgt, posture + 0.2, 0.5)  # every joint accelerates

        res = planned(d0, tgt, posture)
        assert bool(res.converged)
        d = mujoco.MjData(m)
        d.qpos[:] = robot.qpos0
        d.ctrl[:] = np.asarray(res.tau)
        mujoco.mj_step(m, d)  # from rest: the realised acceleration is qvel / dt
        qdd = np.asarray(res.qdd)[upper]
        worst[name] = np.max(np.abs(d.qvel[upper] / m.opt.timestep - qdd) / np.abs(qdd))
    assert worst["integrator"] < ARM_NECK_ACC_RTOL, worst
    assert worst["bare"] > 0.2, worst  # the defect the inertia of the integrator removes


# ----------------------------------------------------------------------------- rollouts
@pytest.mark.parametrize("planner", PLANNERS)
def test_stands_two_seconds(robot, planner):
    roll, m = _run(robot, planner, _schedule(robot, STAND))
    assert not m["fallen"] and not m["stopped"] and m["finite"]
    assert m["wbc_failed_steps"] == 0
    com = roll.steps.com[:, 0]
    assert np.all(np.abs(com[:, 2] - Z_C) < 0.01)  # height within 1 cm
    # the CoM moves over the middle of the feet (it starts 26 mm behind it; the DMPC, whose
    # first 0.25 s of preview penalise the horizontal acceleration through h^s, is the slowest:
    # 11 mm left after 2.4 s)
    assert np.linalg.norm(com[-1, :2]) < 0.015
    # the soles creep under the soft contact (foot_travel) but do not slide (foot_slip)
    assert m["foot_travel_left"] < 5e-3 and m["foot_travel_right"] < 5e-3
    assert m["foot_slip_left"] < 1e-3 and m["foot_slip_right"] < 1e-3


@pytest.mark.parametrize("planner", PLANNERS)
def test_rejects_a_small_push(robot, planner):
    push = (Push(t=0.8, duration=0.1, force=(15.0, 15.0, 0.0)),)
    roll, m = _run(robot, planner, _schedule(robot, STAND, push))
    assert not m["fallen"] and m["finite"]
    com = roll.steps.com[:, 0]
    k_push = int(0.8 / 0.002)
    moved = np.max(np.linalg.norm(com[k_push:, :2] - com[k_push - 1, :2], axis=-1))
    assert moved > 1e-3  # the push did something
    assert np.linalg.norm(com[-1, :2]) < 0.015  # and it was rejected


@pytest.mark.parametrize("planner", PLANNERS)
def test_walks_two_steps(robot, planner):
    sch = _schedule(robot, WALK)
    roll, m = _run(robot, planner, sch, plan=WALK)
    print(f"{planner}: CoP outside the support {m['cop_outside_support_max']:.2e} m max, "
          f"{m['cop_outside_support_time']:.3f} s")  # fmt: skip
    assert not m["fallen"] and m["finite"] and m["wbc_failed_steps"] == 0
    # the CoP stays over the walk plan's support (its soles where they stand)
    assert m["cop_outside_support_max"] < SUPPORT_TOL
    com = roll.steps.com[:, 0]
    assert com[-1, 0] > 0.6 * WALK.step_length  # it went forward
    feet = np.asarray(roll.steps.contact)
    assert (~feet[:, 0]).any() and (~feet[:, 1]).any()  # each foot left the floor


def test_walks_two_steps_with_the_warm_started_admm_qp(robot, zmp_walk):
    """``wbc.solver = "admm"``: the QP's warm start is carried through the scan; the walk
    succeeds with the QP converged (max(r_prim, r_dual) < wbc.admm_tol) in nearly every step
    (measured 2026-12-17: every one of the 1200 here), and its CoM stays on the interior
    point's walk (measured: within 1.4e-5 m)."""
    sch, ip, _ = zmp_walk
    roll, m = _run(robot, "zmp_preview", sch, wbc_solver="admm", plan=WALK)
    np.testing.assert_allclose(roll.steps.com[:, 0], ip.steps.com[:, 0], atol=ADMM_WALK_TOL)
    assert not m["fallen"] and m["finite"] and m["wbc_failed_steps"] == 0
    # measured 0 of 1200; 2 leave room for a step whose residual sits at admm_tol and
    # another CPU's float32 rounding carries over it (a real regression costs many steps)
    assert m["wbc_not_converged_steps"] <= 2
    assert np.all(np.asarray(roll.steps.wbc_iterations) == wbc.WBCConfig().admm_iter)
    assert roll.steps.com[-1, 0, 0] > 0.6 * WALK.step_length
    assert m["foot_travel_left"] < 0.015 and m["foot_travel_right"] < 0.015
    assert m["foot_slip_left"] < 2e-3 and m["foot_slip_right"] < 2e-3


def test_walks_two_steps_with_the_fused_dmpc_kernel(robot):
    """``dmpc.kernel = "fused"`` (jaxdmpc.fused, here its code vmapped by XLA): the same walk
    as the library's solve, to the closed loop's float32 rounding."""
    sch = _schedule(robot, WALK)
    ref, _ = _run(robot, "dmpc", sch, plan=WALK)
    roll, m = _run(robot, "dmpc", sch, kernel="fused", plan=WALK)
    assert not m["fallen"] and m["finite"] and m["wbc_failed_steps"] == 0
    err = np.max(np.abs(roll.steps.com[:, 0] - ref.steps.com[:, 0]))
    print(f"max |CoM fused - CoM xla| = {err:.2e} m")
    assert err < FUSED_WALK_TOL
    its, its_ref = np.asarray(roll.plans.iterations), np.asarray(ref.plans.iterations)
    print(f"DMPC iterations: fused mean {its.mean():.2f}, xla {its_ref.mean():.2f}")
    assert abs(its.mean() - its_ref.mean()) < 0.5


def test_nan_in_the_controller_is_caught(robot):
    """NaN swing references make the QP non-finite for those steps: flagged, safe mode (joint
    PD), the robot keeps standing. A NaN friction estimate (``weights.mu``: the DMPC's cones
    and the QP's) fails the DMPC at every call and the QP at every step: both flagged, the
    loop stays finite (the safe mode's joint PD alone lets the robot fall after ~1 s)."""
    sch = _schedule(robot, STAND)
    swing = np.asarray(sch.swing).copy()
    swing[500:505] = np.nan
    roll, m = _run(robot, "dmpc", sch._replace(swing=jnp.asarray(swing)))
    assert m["wbc_failed_steps"] == 5 and not m["fallen"] and m["finite"]
    assert np.all(np.isfinite(roll.steps.tau))
    w = default_weights(jnp.float32)._replace(mu=jnp.float32(np.nan))  # (refused as input)
    roll, m = _run(robot, "dmpc", sch, weights=w)  # NaN mu: NaN cones in the DMPC and the QP
    # every planner call and QP step of the survival span (the metrics' span) fails
    n_alive = round(m["survival_time"] / 0.002)
    assert m["wbc_failed_steps"] == n_alive > 0
    assert m["planner_failed_calls"] == -(-n_alive // cl.SimConfig().substeps)
    assert m["finite"] and not m["stopped"] and np.all(np.isfinite(roll.steps.tau))


def test_no_dmpc_iteration_after_a_fall_and_nothing_measured_changes(robot):
    """``sim.plan_after_fall=False`` (the default): from the first planner period that starts
    fallen the DMPC runs no iteration. Everything the metrics read (the survival span) is
    bitwise that of the walk whose DMPC solves on (``True``)."""
    sch = _schedule(robot, STAND, (Push(t=0.3, duration=0.1, force=(0.0, 150.0, 0.0)),))
    roll, m = _run(robot, "dmpc", sch)
    roll_on, m_on = _run(robot, "dmpc", sch, plan_after_fall=True)
    assert m["fallen"] and not m["stopped"]
    n_alive = round(m["survival_time"] / 0.002)
    first = n_alive // cl.SimConfig().substeps + 1  # the first period that starts fallen
    for a, b in zip(jax.tree.leaves(roll.steps), jax.tree.leaves(roll_on.steps), strict=True):
        np.testing.assert_array_equal(a[: n_alive + 1], b[: n_alive + 1])
    it, it_on = roll.plans.iterations, roll_on.plans.iterations
    np.testing.assert_array_equal(it[:first], it_on[:first])
    assert np.all(it[first:] == 0) and np.all(it_on[first:] > 0)
    assert not roll.plans.flags[first:, 0].any()  # none reads as converged
    assert m == m_on


def test_a_non_finite_physics_state_stops_the_rollout_frozen(robot):
    """A NaN push at one step makes that step's physics non-finite: the rollout is stopped from
    that step on, for good, and the state (so every record) stays at the last finite one."""
    sch = _schedule(robot, STAND)
    k0 = 600  # 1.2 s
    push = np.asarray(sch.push).copy()
    push[k0, 1] = np.nan
    roll, m = _run(robot, "linear_mpc", sch._replace(push=jnp.asarray(push)))
    s = roll.steps
    assert not s.stopped[:k0].any() and s.stopped[k0:].all()
    assert m["stopped"] and m["finite"] and m["survival_time"] == pytest.approx(k0 * 0.002)
    assert np.isfinite(s.tau).all()  # the controller goes on, on the frozen measurement
    for name in ("com", "cop", "nu", "fz", "foot_force", "foot_vel", "torso"):
        rec = np.asarray(getattr(s, name))
        assert np.isfinite(rec).all(), name
        # the measurement of the state at k0, recorded from k0 on
        np.testing.assert_array_equal(rec[k0:], np.broadcast_to(rec[k0], rec[k0:].shape), name)
    j0 = k0 // cl.SimConfig().substeps + 1  # planner instants after the failed step
    for frame in (roll.plans.qpos, roll.plans.qvel):
        assert np.isfinite(frame).all()
        np.testing.assert_array_equal(frame[j0:], np.broadcast_to(frame[j0], frame[j0:].shape))
    assert not np.array_equal(s.com[k0 - 1], s.com[k0])  # it was moving before


def test_a_failing_planner_holds_the_robot_at_rest(robot):
    """A NaN preview from 0.5 s to the end (right after a push has set the plan moving) fails
    the planner every period: flagged, and the reference holds the position at rest, so the
    robot stands where it was (a hold that kept the plan's velocity and acceleration would run
    the reference away, the robot after it)."""
    push = Push(t=0.3, duration=0.15, force=(0.0, 40.0, 0.0))
    sch = _schedule(robot, STAND, [push])
    preview = np.asarray(sch.preview).copy()
    preview[50:] = np.nan  # planner periods of 10 ms
    roll, m = _run(robot, "linear_mpc", sch._replace(preview=jnp.asarray(preview)))
    J = preview.shape[0]
    assert m["planner_failed_calls"] == J - 50, m["planner_failed_calls"]
    assert not m["fallen"] and m["finite"] and m["wbc_failed_steps"] == 0
    com = np.asarray(roll.steps.com)[:, 0, :2]  # (T, 2) measured CoM position
    k = int(0.5 / 0.002)
    # within 2 cm of where it was when the planner failed (measured 2.6 mm on 2026-12-17; a
    # hold that carried the plan's velocity on would run away at the pushed CoM's speed)
    drift = np.abs(com[-1] - com[k]).max()
    print(f"CoM drift after the planner failed: {1e3 * drift:.1f} mm")
    assert drift < 0.02


def test_constrained_mpc_recovers_from_a_non_finite_preview_window(robot):
    """A NaN preview at planner periods 40-49 only: exactly those calls fail (and are not
    converged), the ADMM state carried past them is the last finite one, so every call after
    converges again, and the robot stands."""
    sch = _schedule(robot, STAND)
    preview = np.asarray(sch.preview).copy()
    preview[40:50] = np.nan
    roll, m = _run(robot, "constrained_mpc", sch._replace(preview=jnp.asarray(preview)))
    failed = np.asarray(roll.plans.failed)
    np.testing.assert_array_equal(np.flatnonzero(failed), np.arange(40, 50))
    conv = np.asarray(roll.plans.flags)[:, 0]
    assert conv[:40].all() and conv[50:].all() and not conv[40:50].any()
    assert not m["fallen"] and m["finite"] and m["wbc_failed_steps"] == 0


def test_qp_matches_quadprog_on_rollout_states(robot, zmp_walk):
    """QPs rebuilt from walking states (double and single support) solved by the default
    whole-body solver (``WBCConfig().solver``) and by quadprog (float64 active set)."""
    sch, roll, _ = zmp_walk
    idx = robot.idx
    cfg = wbc.WBCConfig()

    @jax.jit  # one compile for the five states, not the QP's op-by-op dispatch five times
    def qp_and_solution(meas, tgt, q_post):
        with jax.numpy_rank_promotion("allow"):
            qp, mask, _ = wbc.build_qp(cfg, idx, meas, tgt, q_post, 0.5)
            return qp, mask, wbc.solve(cfg, idx, meas, tgt, q_post, 0.5)

    checked = 0
    for j in (10, 60, 100, 140, 200):  # 0.1 s DS, 0.6 s SS (left stance), 1.0, 1.4, 2.0 s
        qp, mask, res = qp_and_solution(*rollout_wbc_inputs(robot, roll, sch, j))
        x_ref = wbc.solve_reference(qp)
        x = np.concatenate([np.asarray(res.qdd), np.zeros(qp.Q.shape[0] - idx.nv)])
        assert bool(res.converged) and bool(res.finite)
        qdd_ref = x_ref[: idx.nv]
        np.testing.assert_allclose(x[: idx.nv], qdd_ref, atol=QDD_TOL * np.abs(qdd_ref).max())
        f_ref = x_ref[idx.nv : idx.nv + 24].reshape(2, 4, 3) * (idx.total_mass * 9.81 / 8)
        f_ref = f_ref * np.asarray(mask)[:, None, None]
        F0 = idx.total_mass * 9.81 / 8
        np.testing.assert_allclose(np.asarray(res.force), f_ref, atol=FORCE_TOL * F0)
        # the wrench the forces exert (what the dynamics see) agrees much closer
        np.testing.assert_allclose(
            np.asarray(res.force).sum((0, 1)), f_ref.sum((0, 1)), atol=QP_TOL * F0
        )
        checked += int(np.asarray(mask).sum() == 1)
    assert checked >= 1  # at least one single-support QP


@pytest.mark.timeout(420)
def test_batch_of_64_on_cpu_completes(robot):
    """64 environments (two push amplitudes) through the CPU guard of rollout_batch: one
    after the other, so no batched LAPACK call (the deadlock of jaxdmpc.batching, which
    would hang here until the timeout)."""
    sim = cl.SimConfig()
    sch = cl.make_schedule(STAND, sim, DMPCConfig(), robot, 0.05, (), 1.0)
    n = 64
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), sch)
    push = np.zeros((n,) + sch.push.shape, np.float32)
    push[::2, :, 1] = 10.0
    batch = batch._replace(push=jnp.asarray(push))
    w = default_weights(jnp.float32)
    gains = zmp_preview.design(sim.planner_period, Z_C, 100, 1.0, 1e-6)

    def one(s):
        return cl.rollout("zmp_preview", robot, sim, wbc.WBCConfig(), DMPCConfig(), w, s, Z_C,
                          zmp_gains=gains).steps.com  # fmt: skip

    out = jax.jit(cl.rollout_batch(one))(batch)
    out = np.asarray(out)
    assert out.shape == (n, 25, 3, 3) and np.isfinite(out).all()
    assert not np.allclose(out[0], out[1])  # pushed and unpushed environments differ
    np.testing.assert_allclose(out[0], out[2], atol=1e-6)  # same inputs, same result


def test_every_closed_loop_product_is_true_float32(robot):
    # MJX physics, measurements, whole-body QP (every solver) and DMPC inside one rollout:
    # no product may be left to the backend's default (TF32 on an H100 broke the QP).
    sched = _schedule(robot, STAND)
    w = default_weights(jnp.float32)
    for solver in wbc.SOLVERS:
        hlo = (
            jax.jit(
                lambda s, solver=solver: (
                    cl.rollout(
                        "dmpc",
                        robot,
                        cl.SimConfig(),
                        wbc.WBCConfig(solver=solver),
                        DMPCConfig(),
                        w,
                        s,
                        Z_C,
                    ).steps.com
                )  # fmt: skip
            )
            .lower(sched)
            .as_text()
        )
        dots = [ln for ln in hlo.splitlines() if "stablehlo.dot" in ln]
        assert dots and all("precision = [HIGHEST, HIGHEST]" in ln for ln in dots), solver


def test_an_explicit_matmul_precision_wins(robot):
    # true_float32 only fills in JAX's unset default: a caller who picks TF32 or bfloat16
    # for speed gets it in the products the library does not pin itself (the QP's).
    from jaxdmpc.benchmarks.states import standing_wbc_inputs

    cfg = wbc.WBCConfig()
    _, _, meas, tgt, q_post = standing_wbc_inputs(cfg, Z_C)

    def lowered():
        return (
            jax.jit(lambda m: wbc.solve(cfg, robot.idx, m, tgt, q_post, jnp.float32(0.5)).tau)
            .lower(meas)
            .as_text()
        )

    def precisions(hlo):
        return {ln.split("precision = [", 1)[1].split("]", 1)[0]
                for ln in hlo.splitlines() if "stablehlo.dot" in ln}  # fmt: skip

    assert precisions(lowered()) == {"HIGHEST, HIGHEST"}
    with jax.default_matmul_precision("bfloat16"):
        assert precisions(lowered()) - {"HIGHEST, HIGHEST"}


def test_a_plugin_planner_runs_the_closed_loop_as_the_builtin_it_re_implements(robot):
    """The linear MPC through :mod:`jaxdmpc.planners` (tests/known_problems.lmpc_plugin), its
    command NaN at planner calls 100-109, against the built-in linear MPC whose preview is
    NaN at those calls, on a pushed stand: the plug-in sees what the built-in computes from
    and its command is applied, and its failures held, the same way, so every physics record
    is bitwise the built-in's; the failed calls are flagged (failed, flags[2], not
    converged) and its carried counter is rolled back over them."""
    from known_problems import lmpc_plugin

    from jaxdmpc import planners

    push = Push(t=0.3, duration=0.15, force=(0.0, 40.0, 0.0))
    sch = _schedule(robot, STAND, [push])
    preview = np.asarray(sch.preview).copy()
    preview[100:110] = np.nan
    ref, m_ref = _run(robot, "linear_mpc", sch._replace(preview=jnp.asarray(preview)))
    planners.register("cl_lmpc_plugin", lmpc_plugin(100, 110))
    try:
        got, m = _run(robot, "cl_lmpc_plugin", sch)
    finally:
        planners.unregister("cl_lmpc_plugin")
    for a, b, name in zip(jax.tree.leaves(got.steps), jax.tree.leaves(ref.steps),
                          got.steps._fields, strict=True):  # fmt: skip
        np.testing.assert_array_equal(a, b, name)
    failed = np.asarray(got.plans.failed)
    np.testing.assert_array_equal(failed, np.asarray(ref.plans.failed))
    np.testing.assert_array_equal(np.flatnonzero(failed), np.arange(100, 110))
    flags, flags_ref = np.asarray(got.plans.flags), np.asarray(ref.plans.flags)
    np.testing.assert_array_equal(flags[:, 1:], flags_ref[:, 1:])  # the built-in's flags
    np.testing.assert_array_equal(flags[:, 2], failed)
    np.testing.assert_array_equal(flags[:, 0], ~failed)  # its own Command.converged
    assert not flags_ref[:, 0].any()  # (the built-in reports no convergence)
    it = np.asarray(got.plans.iterations)
    np.testing.assert_array_equal(it[100:111], np.full(11, 100))
    assert m == m_ref | {
        "solver_iterations_mean": m["solver_iterations_mean"],
        "solver_iterations_max": m["solver_iterations_max"],
        "solver_not_converged_steps": 10,  # its failed calls, of 100 iterations each
    }
    assert m["solver_nonfinite_steps"] == m_ref["solver_nonfinite_steps"] == 10
    assert not m["fallen"] and m["planner_failed_calls"] == 10


def test_a_plugin_planning_height_and_torso_has_them_tracked(robot):
    """``Planner(height=True, torso=True)`` in the MJX loop: its v and w reach the whole-body
    QP's height and torso tasks. The plug-in (the linear MPC's u) asks, through jerk PDs (a
    triple pole at 8 rad/s), for the CoM 20 mm lower and the torso pitched 0.1 rad. The torso
    follows (0.0998 rad after 2.4 s of standing, measured 2026-12-21); the CoM goes down 4.8
    mm and stays (the posture task, which holds the knees, outweighs the rest: the plan
    starts from the measured height each period). Without ``height`` the loop holds z_ref
    with its stiff PD, without ``torso`` the posture task holds the
    torso upright: 3 mm and 0.03 rad tell the two apart."""
    from known_problems import lmpc_plugin

    from jaxdmpc import planners
    from jaxdmpc.planners import Planner

    base = lmpc_plugin()
    k = jnp.asarray([512.0, 192.0, 24.0], jnp.float32)  # (s + 8)^3

    def step(ctx, n, inp):
        n, cmd = base.step(ctx, n, inp)
        dz = inp.z - jnp.asarray([ctx.z_ref - 0.02, 0.0, 0.0], jnp.float32)
        da = inp.a - jnp.asarray([[0.0, 0.1], [0.0, 0.0], [0.0, 0.0]], jnp.float32)
        return n, cmd._replace(v=-(k @ dz), w=-(k @ da))

    planners.register("cl_height_torso", Planner(base.init, step, height=True, torso=True))
    try:
        roll, m = _run(robot, "cl_height_torso", _schedule(robot, STAND))
    finally:
        planners.unregister("cl_height_torso")
    com, torso = np.asarray(roll.steps.com)[:, 0, 2], np.asarray(roll.steps.torso)
    print(
        f"CoM height {com[0]:.4f} -> {com[-1]:.4f} m (target {Z_C - 0.02}), torso "
        f"{torso[0]} -> {torso[-1]} rad; at 1.2 s {com[600]:.4f} m, {torso[600]} rad"
    )
    assert not m["fallen"] and m["finite"] and m["planner_failed_calls"] == 0
    assert com[-1] < Z_C - 3e-3
    assert abs(torso[-1, 1] - 0.1) < 0.03 and abs(torso[-1, 0]) < 0.03
