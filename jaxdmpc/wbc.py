r"""Whole-body LQP controller: one weighted QP per control step (the paper's reference [16]).

Decision variables (``n = nv + 36``):

.. math::

    x = (\ddot q \in \mathbb R^{nv},\; \tilde f \in \mathbb R^{2\times 4\times 3},\;
         s \in \mathbb R^{2\times 6}),

joint accelerations (free base first), contact forces at the 4 corners of each sole in units
of :math:`F_0 = Mg/8` (so that they are O(1) like the accelerations), and 12 contact slacks
(see below). The torques are an affine function of :math:`(\ddot q, \tilde f)` through the
actuated rows of the dynamics,

.. math::

    \tau = M_a\ddot q + h_a - F_0 \sum_i m_i\,(J_i^\top W_i \tilde f_i)_a,          \tag{W1}

so they are eliminated from the variables; the QP is the one over
:math:`(\ddot q, \tau, f)` with :math:`\tau` solved in closed form, the same optimum at a
third of the KKT size. :math:`J_i` is the 6-D Jacobian of sole i at its centre,
:math:`W_i \in \mathbb R^{6\times 12}` maps its corner forces to the wrench at the centre
(:math:`\sum f_j`, :math:`\sum r_j\times f_j`), :math:`m_i \in \{0, 1\}` says whether sole i is
a contact (planned stance and touching the floor).

Constraints:

* floating-base dynamics (the 6 unactuated rows, equality):
  :math:`M_u\ddot q + h_u = F_0\sum_i m_i (J_i^\top W_i\tilde f_i)_u`;
* stance soles (equality, 6 rows per sole):
  :math:`m_i (J_i\ddot q + \dot J_i\dot q + K_c v_i) + (1 - m_i)\,s_i = 0`. For a swinging sole
  the rows pin its slack to 0 and leave :math:`\ddot q` free, so the equality block keeps
  full row rank with static shapes (``vmap``), whatever the support phase;
* torque limits: :math:`|\tau| \le \tau_{max}` (the actuators' ``ctrlrange``), through (W1);
* linearised friction cones at the corners with the *controller's* estimate
  :math:`\hat\mu`: the 4-sided pyramid that MuJoCo's pyramidal cone is (edges
  :math:`n \pm \mu t_1`, :math:`n \pm \mu t_2`, with :math:`t_1, t_2` the world y and x axes
  on the flat floor), :math:`|\tilde f_x| + |\tilde f_y| \le \hat\mu\tilde f_z`, and
  :math:`\tilde f_z \ge 0` (unilateral). (The axis-aligned square
  :math:`|\tilde f_x|, |\tilde f_y| \le \hat\mu\tilde f_z/\sqrt 2` also lies inside the
  circular cone, but its corners lie outside the simulator's pyramid: a diagonal force that
  it allows at :math:`\hat\mu = \mu` would slide.) A swinging sole's forces do not enter
  the dynamics (:math:`m_i = 0`), and the regularisation drives them to zero, where every
  cone constraint holds.

Cost: :math:`\tfrac12\sum_k w_k\lVert A_k\ddot q - b_k\rVert^2` plus small regularisers on
:math:`\ddot q`, :math:`\tilde f`, :math:`s`, over the tasks of section V.A, each an
acceleration with PD feedback:

* CoM: :math:`J_c\ddot q + \dot J_c\dot q = \ddot c^r + K_p(c^r - c) + K_d(\dot c^r - \dot c)`,
  weight ``w_com`` (top priority);
* torso orientation: :math:`J_t\ddot q + \dot J_t\dot q = \dot\omega^r
  + K_p\,\log(R^r R^\top) + K_d(\omega^r - \omega)`, weight ``w_torso`` (top priority in the
  DMPC framework; 0 in the ZMP framework, where the posture task holds the torso);
* swing sole (6-D, position and orientation), weight ``w_swing``;
* posture: :math:`\ddot q_j = K_p(q^0_j - q_j) - K_d\dot q_j` around the standing pose,
  weight ``w_posture`` (low priority).

Solver (``WBCConfig.solver``), one of two primal-dual interior-point methods (Mehrotra
predictor-corrector, Cholesky solves, a fixed number of iterations ``max_iter``) or an
ADMM, pure JAX and ``vmap``-able:

* ``"nullspace"`` (the default): :mod:`jaxdmpc.ipqp`, the equalities eliminated once per
  QP, then one Cholesky of the null space's size an iteration: 2.2x faster on the QP and
  1.79x on the closed loop on the 2-core CPU, the same accuracy against quadprog (see its
  docstring and BENCHMARKS.md). Written here because no maintained JAX QP solver exploits
  equalities that stay fixed over the iterations;
* ``"qpax"``: ``qpax`` (PyPI, maintained), the full KKT system each iteration; the
  reference the tests compare ``"nullspace"`` with;
* ``"admm"``: :func:`jaxdmpc.admmqp.solve_eq_box`, ADMM on the same null space
  (:func:`admm_form`), ``admm_iter`` iterations warm-started from the previous control
  step's (:attr:`WBCResult.warm`): one factorisation per QP and none in the loop, for the
  GPU, where the interior point's batched Cholesky per iteration is the closed loop's cost.

``WBCConfig.factor`` (:data:`jaxdmpc.linalg.FACTORS`) says how ``"nullspace"`` and ``"admm"``
factor their SPD systems: ``"auto"`` (the default) takes the explicit inverse on CUDA (the
Pallas kernel of :mod:`jaxdmpc.gpu_inverse` under ``vmap``, in place of cuSOLVER's batched
Cholesky and triangular solves) and LAPACK's Cholesky on the CPU, where results are those
of before 2026-12-25 to the bit; ``"cholesky"`` or ``"inverse"`` force one.

Convergence is judged here on the KKT residual (:func:`kkt_residual`) for the interior
points, on ADMM's primal and dual residuals (``admm_tol``) for the ADMM.
The problem is scaled so that its KKT residual is O(1): the cost is divided by ``w_com``, the
dynamics rows by :math:`Mg`, the torque rows by :math:`\tau_{max}`. On the CPU, batched
Cholesky is the deadlock of :mod:`jaxdmpc.batching`: the closed loop never ``vmap``-s this QP there
(``jaxdmpc.batching``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import qpax

from . import admmqp, ipqp
from .errors import ConfigError, check_real
from .linalg import check_factor, true_float32
from .sim.icub import SOLE_HALF_SIZE
from .sim.measure import Measurement, RobotIndex

N_CORNERS = 4
N_FORCE = 2 * N_CORNERS * 3  # 24 corner-force components
N_SLACK = 12
_NEVER = 1e-12  # a qpax tolerance float32 never reaches: run max_iter iterations
SOLVERS = ("qpax", "nullspace", "admm")
"""``WBCConfig.solver`` values: qpax, :func:`jaxdmpc.ipqp.solve_qp`, or
:func:`jaxdmpc.admmqp.solve_eq_box`."""
STRICTLY_POSITIVE = ("tol", "w_com", "w_qdd", "w_force", "w_slack", "admm_rho", "admm_tol")


@dataclasses.dataclass(frozen=True)
class WBCConfig:
    """Gains and weights of the whole-body QP (static; see the module docstring).

    Gains are in 1/s² (``kp_*``) and 1/s (``kd_*``); weights are relative (dimensionless).
    The controller's friction estimate is not here: it is traced (``mu_hat`` of
    :func:`build_qp`, in the closed loop ``weights.mu``, the one the DMPC uses), so that a
    sweep can ``vmap`` over it.
    """

    w_com: float = 100.0
    w_torso: float = 100.0
    w_swing: float = 10.0
    w_posture: float = 1.0
    w_qdd: float = 1e-2
    w_force: float = 0.1
    w_slack: float = 1e-2
    kp_com: float = 50.0
    kd_com: float = 14.0
    kp_height: float = 400.0  # the ZMP framework's stiff CoM-height PD
    kd_height: float = 40.0
    dmpc_height_pd: bool = False  # the DMPC framework tracks its height with kp/kd_height too
    kp_torso: float = 50.0
    kd_torso: float = 14.0
    kp_swing: float = 400.0
    kd_swing: float = 40.0
    kp_posture: float = 10.0
    kd_posture: float = 6.0
    kd_contact: float = 5.0
    tol: float = 1e-4  # KKT residual of the scaled QP judged converged
    max_iter: int = 12  # interior-point iterations (fixed)
    solver: str = "nullspace"  # one of SOLVERS
    # solver "admm" (jaxdmpc.admmqp.solve_eq_box: ADMM on the null space of the equalities),
    # warm-started from the previous control step: iterations (fixed), step rho, and the
    # residual max(r_prim, r_dual) judged converged. 40 warm iterations at rho 0.03 reach
    # r_prim 4.2e-4, r_dual 2.2e-4 on walking QPs, qdd within 6.5e-5 of quadprog's
    # (experiments/wbc_admm_accuracy.py); 1e-3 leaves them a margin of 2.4.
    admm_iter: int = 40
    admm_rho: float = 0.03
    admm_tol: float = 1e-3
    # how "nullspace" factors its Newton matrices and "admm" its KKT matrix, one of
    # jaxdmpc.linalg.FACTORS: "auto" = the explicit inverse on CUDA (the Pallas kernel under
    # vmap), LAPACK's Cholesky on the CPU (where results are as before 2026-12-25)
    factor: str = "auto"

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "solver":
                if not (isinstance(v, str) and v in SOLVERS):
                    raise ConfigError(f"wbc.{f.name}", v, "one of " + ", ".join(map(repr, SOLVERS)))
                continue
            if f.name == "factor":
                check_factor(f"wbc.{f.name}", v)
                continue
            if f.name == "dmpc_height_pd":
                if not isinstance(v, bool):
                    raise ConfigError(f"wbc.{f.name}", v, "a boolean (true or false)")
                continue
            if f.name in ("max_iter", "admm_iter"):
                if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                    raise ConfigError(f"wbc.{f.name}", v, "an integer >= 1")
                continue
            check_real(f"wbc.{f.name}", v, 0.0, low_open=f.name in STRICTLY_POSITIVE)


class Targets(NamedTuple):
    """Task references of one control step (world frame).

    com: (3, 3) CoM (position, velocity, acceleration) reference.
    torso: (3, 3) torso rotation-vector reference relative to the nominal orientation
      (angle, rate, acceleration) about (x, y, z).
    torso_weight: () scale on ``w_torso`` (0 in the ZMP framework).
    stance: (2,) bool, planned stance of (left, right).
    swing: (2, 3, 3) sole-centre (position, velocity, acceleration) references per foot.
    com_gains: (2, 3) (kp, kd) per CoM axis.
    torso_nominal: (3, 3) chest orientation of the standing pose (the zero of ``torso``).
    foot_nominal: (2, 3, 3) sole orientations of the standing pose.
    """

    com: jnp.ndarray
    torso: jnp.ndarray
    torso_weight: jnp.ndarray
    stance: jnp.ndarray
    swing: jnp.ndarray
    com_gains: jnp.ndarray
    torso_nominal: jnp.ndarray
    foot_nominal: jnp.ndarray


class QP(NamedTuple):
    """``min ½xᵀQx + cᵀx  s.t.  Ax = b, Gx <= h`` (qpax's form)."""

    Q: jnp.ndarray
    c: jnp.ndarray
    A: jnp.ndarray
    b: jnp.ndarray
    G: jnp.ndarray
    h: jnp.ndarray


class WBCResult(NamedTuple):
    """tau: (nu,) torques N·m; qdd: (nv,); force: (2, 4, 3) corner forces N; contact: (2,)
    the contact mask used; converged: () bool; iterations: () int32; finite: () bool;
    warm: the next solve's warm start (``solver="admm"``: (z, y), one entry per row of
    :func:`admm_form`, shape (:func:`n_admm_rows`,) each; after a non-finite solve the warm
    start that solve was given, handed on; None for the other solvers). The QP leaves the
    joint accelerations free, so it has had a solution wherever checked: the standing QP
    with every torque limit cut to 1 % still has one (HiGHS, 2026-12-21), where the ADMM
    reads not converged (r_prim 0.2 after 4000 iterations, slow, not stuck) and its
    infeasibility certificate (:func:`jaxdmpc.admmqp.primal_infeasible`) does not fire. A
    QP without solution would read as not converged, its multipliers handed on as they
    are."""

    tau: jnp.ndarray
    qdd: jnp.ndarray
    force: jnp.ndarray
    contact: jnp.ndarray
    converged: jnp.ndarray
    iterations: jnp.ndarray
    finite: jnp.ndarray
    warm: tuple | None = None


def n_constraints(idx: RobotIndex) -> tuple[int, int]:
    """(equality rows, inequality rows) of the whole-body QP: the 6 unactuated dynamics rows
    and 6 per sole; torque limits (two-sided) and 5 pyramid rows per corner."""
    return 6 + 12, 2 * idx.nu + 5 * 2 * N_CORNERS


def n_admm_rows(idx: RobotIndex) -> int:
    """Rows of :func:`admm_form`'s C: one two-sided row per torque limit and the pyramid
    rows (the QP's ``2 nu`` one-sided torque rows become ``nu``; the equalities are
    eliminated, not rows)."""
    _, p = n_constraints(idx)
    return p - idx.nu


def admm_form(qp: QP, nu: int):
    """The QP of :func:`build_qp` as ``Ax = b, lo <= C x <= hi`` for
    :func:`jaxdmpc.admmqp.solve_eq_box`: (Q, c, A, b, C, lo, hi).

    :func:`build_qp` writes each torque limit as two rows, ``T x <= 1 - t0`` and
    ``-T x <= 1 + t0`` (``G``'s first ``2 nu`` rows); here they are one row
    ``-(1 + t0) <= T x <= 1 - t0``. Same feasible set, 32 rows fewer: the ADMM's iteration
    matrix (rows squared) has 72^2 entries instead of 104^2, the memory it reads each
    iteration.
    """
    dtype = qp.Q.dtype
    T, G_f = qp.G[:nu], qp.G[2 * nu :]
    C = jnp.concatenate([T, G_f], 0)
    lo = jnp.concatenate([-qp.h[nu : 2 * nu], jnp.full((G_f.shape[0],), -jnp.inf, dtype)])
    hi = jnp.concatenate([qp.h[:nu], qp.h[2 * nu :]])
    return qp.Q, qp.c, qp.A, qp.b, C, lo, hi


def cold_start(idx: RobotIndex, dtype=jnp.float32):
    """The warm start of a first ``solver="admm"`` solve (zeros, one entry per row of
    :func:`admm_form`)."""
    return admmqp.cold_start(n_admm_rows(idx), dtype=dtype)


def _skew(v):
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def rotation_log(R):
    """Rotation vector of R (3, 3): axis * angle, stable near the identity."""
    cos = jnp.clip((jnp.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    angle = jnp.arccos(cos)
    w = jnp.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = jnp.sin(angle)
    scale = jnp.where(s > 1e-4, angle / (2.0 * jnp.where(s > 1e-4, s, 1.0)), 0.5 + angle**2 / 12)
    return w * scale


def rotation_exp(v):
    """Rotation matrix of the rotation vector v (3,) (Rodrigues)."""
    th2 = jnp.sum(v * v)
    th = jnp.sqrt(th2 + 1e-30)
    K = _skew(v)
    a = jnp.where(th2 > 1e-8, jnp.sin(th) / th, 1.0 - th2 / 6.0)
    b = jnp.where(th2 > 1e-8, (1.0 - jnp.cos(th)) / (th2 + 1e-30), 0.5 - th2 / 24.0)
    return jnp.eye(3, dtype=v.dtype) + a * K + b * (K @ K)


def corner_offsets(foot_rot):
    """World offsets (2, 4, 3) of the sole corners (bottom face) from the sole centres."""
    hx, hy, hz = SOLE_HALF_SIZE
    local = np.asarray([[sx * hx, sy * hy, -hz] for sx in (1, -1) for sy in (1, -1)])
    return jnp.einsum("fij,cj->fci", foot_rot, jnp.asarray(local, foot_rot.dtype))


def wrench_maps(foot_rot):
    """W (2, 6, 12): corner forces of each sole to the wrench at its centre."""
    r = corner_offsets(foot_rot)  # (2, 4, 3)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=foot_rot.dtype), (2, N_CORNERS, 3, 3))
    top = jnp.concatenate(list(jnp.moveaxis(eye, 1, 0)), axis=-1)  # (2, 3, 12)
    bot = jnp.concatenate(list(jnp.moveaxis(_skew(r), 1, 0)), axis=-1)  # (2, 3, 12)
    return jnp.concatenate([top, bot], axis=1)


def contact_mask(meas: Measurement, targets: Targets):
    """Sole i is a contact when it is planned stance and touches the floor."""
    return targets.stance & meas.in_contact


@true_float32
def build_qp(
    cfg: WBCConfig, idx: RobotIndex, meas: Measurement, targets: Targets, q_posture, mu_hat
) -> tuple[QP, jnp.ndarray, jnp.ndarray]:
    """The scaled QP of the module docstring, (QP, contact mask (2,), F_0 ())."""
    dtype = meas.M.dtype
    nv = idx.nv
    n = nv + N_FORCE + N_SLACK
    mass_g = idx.total_mass * 9.81
    F0 = mass_g / (2 * N_CORNERS)
    mask = contact_mask(meas, targets)
    m = mask.astype(dtype)

    W = wrench_maps(meas.foot_rot)  # (2, 6, 12)
    JtW = jnp.einsum("fkv,fkc->fvc", meas.J_foot, W) * (F0 * m)[:, None, None]  # (2, nv, 12)
    JtW = jnp.concatenate([JtW[0], JtW[1]], axis=-1)  # (nv, 24)

    # ---- cost: sum_k w_k ||A_k qdd - b_k||^2 / 2, divided by w_com
    def task(A, b, w):
        w = jnp.asarray(w, dtype) / cfg.w_com
        Aw = A * w[..., None] if jnp.ndim(w) else A * w
        return Aw.T @ A, -(Aw.T @ b)

    c_err = targets.com[0] - meas.com[0]
    v_err = targets.com[1] - meas.com[1]
    kp, kd = targets.com_gains[0], targets.com_gains[1]
    a_com = targets.com[2] + kp * c_err + kd * v_err
    H1, g1 = task(meas.J_com, a_com - meas.dJdq_com, jnp.full((3,), cfg.w_com, dtype))

    R_ref = rotation_exp(targets.torso[0]) @ targets.torso_nominal
    e_rot = rotation_log(R_ref @ meas.torso_rot.T)
    a_torso = (
        targets.torso[2]
        + cfg.kp_torso * e_rot
        + cfg.kd_torso * (targets.torso[1] - meas.torso_omega)
    )
    w_t = cfg.w_torso * targets.torso_weight
    H2, g2 = task(meas.J_torso, a_torso - meas.dJdq_torso, jnp.full((3,), w_t, dtype))

    Hs = jnp.zeros((nv, nv), dtype)
    gs = jnp.zeros((nv,), dtype)
    for i in range(2):
        ref = targets.swing[i]
        p_err = ref[0] - meas.foot_pos[i]
        v_err = ref[1] - meas.foot_vel[i, :3]
        a_lin = ref[2] + cfg.kp_swing * p_err + cfg.kd_swing * v_err
        # the sole keeps its standing orientation (flat, heading straight)
        r_err = rotation_log(targets.foot_nominal[i] @ meas.foot_rot[i].T)
        a_ang = cfg.kp_swing * r_err - cfg.kd_swing * meas.foot_vel[i, 3:]
        a_foot = jnp.concatenate([a_lin, a_ang]) - meas.dJdq_foot[i]
        w = cfg.w_swing * (1.0 - m[i])
        Hi, gi = task(meas.J_foot[i], a_foot, jnp.full((6,), w, dtype))
        Hs, gs = Hs + Hi, gs + gi

    act = idx.actuated_dofs
    S = jnp.zeros((idx.nu, nv), dtype).at[jnp.arange(idx.nu), act].set(1.0)
    qj = meas.q[idx.actuated_qpos]
    a_post = cfg.kp_posture * (q_posture - qj) - cfg.kd_posture * meas.qd[act]
    H4, g4 = task(S, a_post, jnp.full((idx.nu,), cfg.w_posture, dtype))

    Hq = H1 + H2 + Hs + H4 + (cfg.w_qdd / cfg.w_com) * jnp.eye(nv, dtype=dtype)
    gq = g1 + g2 + gs + g4
    Q = jnp.zeros((n, n), dtype)
    Q = Q.at[:nv, :nv].set(Hq)
    Q = Q.at[nv : nv + N_FORCE, nv : nv + N_FORCE].set(
        (cfg.w_force / cfg.w_com) * jnp.eye(N_FORCE, dtype=dtype)
    )
    Q = Q.at[nv + N_FORCE :, nv + N_FORCE :].set(
        (cfg.w_slack / cfg.w_com) * jnp.eye(N_SLACK, dtype=dtype)
    )
    c = jnp.concatenate([gq, jnp.zeros((N_FORCE + N_SLACK,), dtype)])

    # ---- equalities: floating-base dynamics (scaled by 1/Mg), stance soles
    unact = np.setdiff1d(np.arange(nv), act)
    A_dyn = (
        jnp.concatenate(
            [meas.M[unact], -JtW[unact], jnp.zeros((unact.size, N_SLACK), dtype)], axis=1
        )
        / mass_g
    )
    b_dyn = -meas.h[unact] / mass_g
    A_rows, b_rows = [A_dyn], [b_dyn]
    for i in range(2):
        slack = (
            jnp.zeros((6, N_SLACK), dtype)
            .at[:, 6 * i : 6 * i + 6]
            .set((1.0 - m[i]) * jnp.eye(6, dtype=dtype))
        )
        A_i = jnp.concatenate([m[i] * meas.J_foot[i], jnp.zeros((6, N_FORCE), dtype), slack], 1)
        b_i = -m[i] * (meas.dJdq_foot[i] + cfg.kd_contact * meas.foot_vel[i])
        A_rows.append(A_i)
        b_rows.append(b_i)
    A = jnp.concatenate(A_rows, 0)
    b = jnp.concatenate(b_rows, 0)

    # ---- inequalities: torque limits (scaled by 1/tau_max), friction pyramids, f_z >= 0
    tmax = jnp.asarray(idx.torque_limit, dtype)
    T_x = jnp.concatenate([meas.M[act], -JtW[act], jnp.zeros((idx.nu, N_SLACK), dtype)], 1)
    T_x = T_x / tmax[:, None]
    t0 = meas.h[act] / tmax
    mu = jnp.asarray(mu_hat, dtype)
    one, zero = jnp.ones((), dtype), jnp.zeros((), dtype)
    cone = jnp.stack(
        [jnp.stack(r) for r in (
            (one, one, -mu), (one, -one, -mu), (-one, one, -mu), (-one, -one, -mu),
            (zero, zero, -one))]
    )  # fmt: skip
    G_f = jnp.kron(jnp.eye(2 * N_CORNERS, dtype=dtype), cone)  # (40, 24)
    G_f = jnp.concatenate(
        [jnp.zeros((G_f.shape[0], nv), dtype), G_f,
         jnp.zeros((G_f.shape[0], N_SLACK), dtype)], 1
    )  # fmt: skip
    G = jnp.concatenate([T_x, -T_x, G_f], 0)
    h = jnp.concatenate([1.0 - t0, 1.0 + t0, jnp.zeros((G_f.shape[0],), dtype)])
    return QP(Q, c, A, b, G, h), mask, jnp.asarray(F0, dtype)


@true_float32
def solve(
    cfg: WBCConfig,
    idx: RobotIndex,
    meas: Measurement,
    targets: Targets,
    q_posture,
    mu_hat,
    warm=None,
) -> WBCResult:
    """Build and solve the QP; torques from (W1), clipped to the limits.

    A non-finite solution (or measurement) gives ``finite = False`` and zero outputs (torques,
    accelerations and forces): the caller decides the safe mode
    (:mod:`jaxdmpc.sim.closed_loop`). ``warm``: the previous result's ``warm``
    (``solver="admm"``; default :func:`cold_start`); ignored by the other solvers. The
    result's ``warm`` is this solve's, or after a non-finite one the ``warm`` it was given.
    """
    with jax.numpy_rank_promotion("allow"):
        return _solve(cfg, idx, meas, targets, q_posture, mu_hat, warm)


def _solve(cfg, idx, meas, targets, q_posture, mu_hat, warm=None):
    qp, mask, F0 = build_qp(cfg, idx, meas, targets, q_posture, mu_hat)
    if cfg.solver == "admm":
        if warm is None:
            warm = cold_start(idx, qp.Q.dtype)
        r = admmqp.solve_eq_box(
            *admm_form(qp, idx.nu),
            iters=cfg.admm_iter,
            rho=cfg.admm_rho,
            warm=warm,
            factor=cfg.factor,
        )
        ok = jnp.all(jnp.isfinite(r.x)) & jnp.all(jnp.isfinite(r.z)) & jnp.all(jnp.isfinite(r.y))
        # a non-finite solve (NaN data: the closed loop's safe mode) hands on the warm start
        # it was given, not zeros: the next QP starts where the last finite one ended rather
        # than cold (40 cold iterations leave walking QPs' qdd 2.5e-4 off quadprog's, 40
        # warm 6.5e-5: BENCHMARKS.md, the null-space ADMM)
        nxt = jax.tree.map(lambda a, w: jnp.where(ok, a, w), (r.z, r.y), tuple(warm))
        conv = jnp.maximum(r.r_prim, r.r_dual) < cfg.admm_tol
        return _result(idx, meas, r.x, mask, F0, conv, cfg.admm_iter, nxt)
    # qpax's own stop tests the KKT residual with the slacks floored at sqrt(eps) (3.5e-4 in
    # float32), so below that tolerance it never fires with active constraints: run
    # max_iter iterations (measured: 10 reach 1e-5 of quadprog's solution on standing QPs) and
    # judge convergence here on the unfloored residuals. ipqp floors alike and has no stop.
    if cfg.solver == "nullspace":
        x, s, z, y, iters = ipqp.solve_qp(
            qp.Q, qp.c, qp.A, qp.b, qp.G, qp.h, iters=cfg.max_iter, factor=cfg.factor
        )
    else:
        x, s, z, y, _, iters = qpax.solve_qp(
            qp.Q, qp.c, qp.A, qp.b, qp.G, qp.h, solver_tol=_NEVER, max_iter=cfg.max_iter
        )
    conv = kkt_residual(qp, x, s, z, y) < cfg.tol
    return _result(idx, meas, x, mask, F0, conv, iters, None)


def _result(idx, meas, x, mask, F0, conv, iters, warm):
    nv = idx.nv
    finite = jnp.all(jnp.isfinite(x))
    x = jnp.where(finite, x, 0.0)
    qdd = x[:nv]
    ft = x[nv : nv + N_FORCE]
    tau = jnp.where(finite, torques(idx, meas, qdd, ft, mask, F0), 0.0)  # not bare bias torques
    force = (F0 * ft).reshape(2, N_CORNERS, 3) * mask[:, None, None]
    return WBCResult(
        tau=jnp.clip(tau, -idx.torque_limit, idx.torque_limit),
        qdd=qdd,
        force=force,
        contact=mask,
        converged=conv & finite,
        iterations=jnp.asarray(iters, jnp.int32),
        finite=finite,
        warm=warm,
    )


def kkt_residual(qp: QP, x, s, z, y):
    """Largest of: stationarity, equality and inequality violation, complementarity."""
    r1 = qp.Q @ x + qp.c + qp.A.T @ y + qp.G.T @ z
    r4 = qp.A @ x - qp.b
    viol = jnp.maximum(qp.G @ x - qp.h, 0.0)
    comp = jnp.abs(jnp.maximum(s, 0.0) * jnp.maximum(z, 0.0))
    return jnp.max(
        jnp.stack([jnp.max(jnp.abs(r1)), jnp.max(jnp.abs(r4)), jnp.max(viol), jnp.max(comp)])
    )


def torques(idx: RobotIndex, meas: Measurement, qdd, f_scaled, mask, F0):
    """(W1): the actuated rows of the dynamics for (qdd, corner forces / F0)."""
    W = wrench_maps(meas.foot_rot)
    m = mask.astype(qdd.dtype)
    f = f_scaled.reshape(2, 12) * (F0 * m)[:, None]
    gen = jnp.einsum("fkv,fkc,fc->v", meas.J_foot, W, f)
    act = idx.actuated_dofs
    return meas.M[act] @ qdd + meas.h[act] - gen[act]


def solve_reference(qp: QP) -> np.ndarray:
    """The same QP by ``quadprog`` (Goldfarb-Idnani active set, float64, CPU): the tests'
    reference. quadprog solves min ½xᵀGx − aᵀx s.t. Cᵀx >= b with the first meq equalities."""
    import quadprog

    Q = np.asarray(qp.Q, np.float64)
    Q = 0.5 * (Q + Q.T)
    A = np.asarray(qp.A, np.float64)
    G = np.asarray(qp.G, np.float64)
    C = np.concatenate([A, -G], 0).T
    bb = np.concatenate([np.asarray(qp.b, np.float64), -np.asarray(qp.h, np.float64)])
    return quadprog.solve_qp(Q, -np.asarray(qp.c, np.float64), C, bb, meq=A.shape[0])[0]
