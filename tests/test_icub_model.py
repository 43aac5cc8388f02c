"""The iCub MuJoCo model: sizes, contacts, MJX against MuJoCo C, friction batches, MJCF export.

CPU-sized: MJX costs ≈ 15-50 s to compile per jitted function on 2 cores, so one function is
compiled, a PD-held ``mjx.step`` vmapped over a batch of 2 floor frictions
(:func:`icub.friction_batch`), and both MJX tests use it: the MJX-vs-C test runs it with
μ = 0.5 twice (instance 0 against C, instance 1 must equal instance 0), the friction test with
two different μ. MJX's own code broadcasts implicitly, so its calls are traced under
``jax.numpy_rank_promotion("allow")`` while conftest.py keeps "raise" for everything else.
"""

import itertools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from known_problems import pd_hold
from mujoco import mjx

from jaxdmpc.errors import ConfigError
from jaxdmpc.sim import icub

ICUB_MASS = 33.06  # kg, the sum of the URDF link masses (icub-models, iCubGazeboV2_5)
MASS_RTOL = 0.01
N_STEPS = 200  # 0.4 s at 2 ms
BATCH = 2  # two μ per call: the one compiled shape
# MJX (float32) against MuJoCo C (float64), same options, same PD law, 200 steps: measured
# max |Δqpos| = 1.0e-5 rad with this vmapped step (7.3e-6 unbatched; base position 4.8e-7 m),
# growing to 3.9e-5 by step 400 as contact dynamics amplify round-off. 1e-4 is a ~10x margin
# over the measurement; a modelling difference (a missing actuator, another integrator or
# solver setting) shows within a few steps at > 1e-3.
MJX_QPOS_ATOL = 1e-4
# Instances of one batch must not interact: instance i of a mixed-μ batch against instance i
# of a batch holding μ_i twice is the same arithmetic, so only exact float32 ties are
# expected; 1e-6 allows for a different reduction order. The two μ instances differ by ~2e-3.
BATCH_ATOL = 1e-6


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return icub.build_icub()


@pytest.fixture(scope="module")
def standing(model: mujoco.MjModel) -> np.ndarray:
    return icub.standing_qpos(model)


@pytest.fixture(scope="module")
def mx(model: mujoco.MjModel) -> mjx.Model:
    return mjx.put_model(model)


_pd_ctrl = pd_hold  # the PD law of known_problems.py (its gains: there)


def _pd_step(mx: mjx.Model, dx: mjx.Data, qref: jax.Array) -> mjx.Data:
    with jax.numpy_rank_promotion("allow"):
        return mjx.step(mx, dx.replace(ctrl=_pd_ctrl(dx.qpos, dx.qvel, qref)))


@pytest.fixture(scope="module")
def batched_step(mx: mjx.Model):
    """``(mus (2,), data batched over 2, qref) -> data``: the one compiled MJX function."""
    _, in_axes = icub.friction_batch(mx, jnp.zeros(BATCH))
    step = jax.jit(jax.vmap(_pd_step, in_axes=(in_axes, 0, None)))

    device = jax.devices()[0]

    def run(mus, dx, qref):
        batched, _ = icub.friction_batch(mx, mus)
        # Commit every input to one device: a mix of committed (put_model, step outputs) and
        # uncommitted (make_data, jnp) arrays gives another compile key, i.e. a recompile.
        return step(*jax.device_put((batched, dx, qref), device))

    return run


def _batch_data(mx: mjx.Model, qpos: np.ndarray, qvel: np.ndarray | None = None) -> mjx.Data:
    dx = mjx.make_data(mx).replace(qpos=jnp.asarray(qpos, jnp.float32))
    if qvel is not None:
        dx = dx.replace(qvel=jnp.asarray(qvel, jnp.float32))
    return jax.tree_util.tree_map(lambda x: jnp.stack([x] * BATCH), dx)


def test_sizes_and_names(model: mujoco.MjModel):
    assert (model.nq, model.nv, model.nu) == (39, 38, 32)
    assert model.body_mass.sum() == pytest.approx(ICUB_MASS, rel=MASS_RTOL)
    hinges = [model.joint(j).name for j in range(model.njnt) if model.jnt_type[j] == 3]
    assert [model.actuator(a).name for a in range(model.nu)] == hinges
    assert np.all(model.actuator_trnid[:, 0] == [model.joint(n).id for n in hinges])
    lo, hi = model.actuator_ctrlrange.T
    assert np.all(lo == -hi) and np.all(hi > 0) and np.all(hi < icub.PLACEHOLDER_EFFORT)
    assert model.actuator_ctrlrange[model.actuator("l_knee").id, 1] == 37.0  # from the URDF
    assert model.body(icub.WAIST_BODY).id == model.jnt_bodyid[model.joint(icub.FREE_JOINT).id]
    assert model.site_bodyid[model.site(icub.WAIST_SITE).id] == model.body(icub.WAIST_BODY).id
    assert model.body(icub.TORSO_BODY).id > 0
    for geom, body in zip(icub.SOLE_GEOMS, icub.FOOT_BODIES, strict=True):
        g = model.geom(geom)
        assert model.body(g.bodyid[0]).name == body
        np.testing.assert_allclose(g.size, icub.SOLE_HALF_SIZE)
    floor = model.geom(icub.FLOOR_GEOM)
    assert floor.friction[0] == 0.5
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert model.opt.timestep == 0.002
    assert model.nmesh > 30  # meshes are kept for drawing


def test_only_soles_touch_the_floor(model: mujoco.MjModel, standing: np.ndarray):
    ct, ca = model.geom_contype, model.geom_conaffinity
    pairs = {
        frozenset((model.geom(a).name, model.geom(b).name))
        for a, b in itertools.combinations(range(model.ngeom), 2)
        if (ct[a] & ca[b]) or (ct[b] & ca[a])
    }
    assert pairs == {frozenset((icub.FLOOR_GEOM, sole)) for sole in icub.SOLE_GEOMS}
    mesh = model.geom_type == mujoco.mjtGeom.mjGEOM_MESH
    assert mesh.sum() > 30 and not ct[mesh].any() and not ca[mesh].any()

    data = mujoco.MjData(model)
    data.qpos[:] = standing
    mujoco.mj_forward(model, data)
    assert data.ncon == 8  # 4 box corners per sole
    floor = model.geom(icub.FLOOR_GEOM).id
    soles = {model.geom(n).id for n in icub.SOLE_GEOMS}
    for c in data.contact[: data.ncon]:
        assert floor in (c.geom1, c.geom2) and ({c.geom1, c.geom2} - {floor}) <= soles
        assert -1e-3 < c.dist <= 0.0


def test_standing_pose_is_upright_and_flat(model: mujoco.MjModel, standing: np.ndarray):
    data = mujoco.MjData(model)
    data.qpos[:] = standing
    mujoco.mj_kinematics(model, data)
    np.testing.assert_allclose(standing[3:7], [1.0, 0.0, 0.0, 0.0])
    assert standing[model.joint("l_knee").qposadr[0]] == pytest.approx(-icub.KNEE_BEND)
    for name in icub.SOLE_GEOMS:
        z_axis = data.geom_xmat[model.geom(name).id].reshape(3, 3)[:, 2]
        assert abs(abs(z_axis[2]) - 1.0) < 1e-6  # sole parallel to the floor
    hinges = model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE
    q = standing[model.jnt_qposadr[hinges]]
    lo, hi = model.jnt_range[hinges].T
    assert np.all((lo <= q) & (q <= hi))


@pytest.mark.timeout(300)
def test_mjx_step_matches_mujoco_c(model, standing, mx, batched_step):
    assert not jax.config.jax_enable_x64  # float32 MJX against float64 C
    data = mujoco.MjData(model)
    data.qpos[:] = standing
    dx = _batch_data(mx, standing)
    mus = jnp.full(BATCH, model.geom(icub.FLOOR_GEOM).friction[0])
    qref = jnp.asarray(standing[7:], jnp.float32)
    c_traj, mjx_traj = [], []
    for _ in range(N_STEPS):
        data.ctrl[:] = _pd_ctrl(data.qpos, data.qvel, standing[7:])
        mujoco.mj_step(model, data)
        dx = batched_step(mus, dx, qref)
        c_traj.append(data.qpos.copy())
        mjx_traj.append(dx.qpos)
    mjx_traj = np.asarray(jnp.stack(mjx_traj))  # (N_STEPS, BATCH, nq)
    c_traj = np.stack(c_traj)
    assert dx.qpos.dtype == jnp.float32
    np.testing.assert_array_equal(mjx_traj[:, 1], mjx_traj[:, 0])  # same μ, same trajectory
    deviation = np.abs(mjx_traj[:, 0] - c_traj).max()
    print(f"MJX vs C, {N_STEPS} steps: max |dqpos| = {deviation:.2e}")
    assert deviation < MJX_QPOS_ATOL
    # The comparison is meaningful only if the robot stood: still upright, on 8 contacts.
    assert data.ncon == 8 and abs(data.qpos[2] - standing[2]) < 0.01


@pytest.mark.timeout(300)
def test_friction_batch_vmaps_over_mu(model, standing, mx, batched_step):
    floor = icub.floor_geom_id(mx)
    mus = jnp.array([0.2, 0.8])
    batched, in_axes = icub.friction_batch(mx, mus)
    assert batched.geom_friction.shape == (BATCH, model.ngeom, 3)
    np.testing.assert_allclose(batched.geom_friction[:, floor, 0], mus)
    others = np.delete(np.asarray(batched.geom_friction), floor, axis=1)
    np.testing.assert_array_equal(others[0], others[1])
    np.testing.assert_array_equal(others[0], np.delete(np.asarray(mx.geom_friction), floor, 0))
    assert in_axes.geom_friction == 0 and in_axes.body_mass is None

    qvel = np.zeros(model.nv)
    qvel[0] = 1.0  # a sliding start, so that the floor friction matters in one step
    dx = _batch_data(mx, standing, qvel)
    qref = jnp.asarray(standing[7:], jnp.float32)
    out = batched_step(mus, dx, qref)
    assert out.qvel.shape == (BATCH, model.nv)
    assert np.abs(out.qvel[0] - out.qvel[1]).max() > 100 * BATCH_ATOL  # μ is felt
    for i, mu in enumerate(np.asarray(mus)):
        ref = batched_step(jnp.full(BATCH, mu), dx, qref)  # μ_i in both instances
        np.testing.assert_allclose(out.qvel[i], ref.qvel[0], rtol=0, atol=BATCH_ATOL)
        np.testing.assert_allclose(out.qpos[i], ref.qpos[0], rtol=0, atol=BATCH_ATOL)


def test_friction_batch_rejects_non_vector(mx):
    with pytest.raises(ConfigError, match="mus"):
        icub.friction_batch(mx, jnp.ones((2, 2)))


def test_save_mjcf_round_trip(model: mujoco.MjModel, tmp_path):
    edited = icub.build_icub(friction=0.3)
    edited.geom_friction[edited.geom(icub.FLOOR_GEOM).id, 0] = 0.7  # kept by copy_back
    path = tmp_path / "icub.xml"
    icub.save_mjcf(edited, path)
    loaded = mujoco.MjModel.from_xml_path(str(path))
    assert (loaded.nq, loaded.nv, loaded.nu) == (model.nq, model.nv, model.nu)
    assert (loaded.ngeom, loaded.nmesh) == (model.ngeom, model.nmesh)
    # to_xml writes masses with 6 significant digits
    assert loaded.body_mass.sum() == pytest.approx(model.body_mass.sum(), rel=1e-6)
    assert loaded.geom(icub.FLOOR_GEOM).friction[0] == pytest.approx(0.7)
    np.testing.assert_array_equal(loaded.actuator_ctrlrange, model.actuator_ctrlrange)


def test_robot_names_and_errors():
    robots = icub.available_robots()
    assert icub.DEFAULT_ROBOT in robots and "iCubGazeboV2_7" in robots
    with pytest.raises(ConfigError, match="iCubGazeboV2_5"):
        icub.build_icub("iCubNowhere")
    with pytest.raises(ConfigError, match="friction"):
        icub.build_icub(friction=0.0)
    with pytest.raises(ConfigError, match="timestep"):
        icub.build_icub(timestep=-1.0)
    config = icub.default_config()
    assert (config.robot, config.friction, config.timestep) == (icub.DEFAULT_ROBOT, 0.5, 0.002)
