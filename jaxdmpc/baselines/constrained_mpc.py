r"""Linear MPC of Wieber 2006 with the ZMP constrained to the support: a QP solved by ADMM.

Wieber's contribution over Kajita's preview control (his section IV-V) is the constraint: the
previewed ZMP must stay in the support polygon at every step of the horizon, so that a
perturbed state is driven back by the motion that keeps the ZMP feasible rather than the
one that tracks a ZMP reference. Cart-table model at constant CoM height z_c as in
:mod:`jaxdmpc.baselines.linear_mpc`: over N steps the previewed ZMP is Z = F + P U, with
F = P_x \hat c_k the free response and P lower triangular (:func:`linear_mpc.zmp_maps`), one
matrix for both axes. The problem, per control step:

.. math::

    \min_U \; \tfrac{q}{2} \|Z - Z^r\|^2 + \tfrac{r}{2} \|U\|^2
    \quad\text{s.t.}\quad Z_i \in S_i - \text{margin}, \; i = 1..N,

S_i the planned support at step i (the stance sole, or in double support the convex hull of
both soles, :mod:`jaxdmpc.support`), shrunk by ``margin`` on every side. q > 0 is Wieber's
constrained ZMP tracking: it equals the unconstrained linear MPC (the paper's baseline)
wherever no constraint binds. q = 0 is his trajectory-free scheme: jerks as small as the
constraints allow, no ZMP reference at all.

Solver: ADMM on the split Z = F + P U (Boyd et al. 2011, over-relaxed as in OSQP), the
constraint applied by the closed-form projection on S_i and the objective's step in closed
form:

.. math::

    w = q (Z^r - F) + \rho (z - F) - y, \qquad \tilde Z = F + M w, \quad
    M = P K^{-1} P^\top, \; K = (q + \rho) P^\top P + r I,

    \hat Z = \alpha \tilde Z + (1 - \alpha) z, \qquad
    z \leftarrow \operatorname{prox}(\hat Z + y / \rho), \qquad
    y \leftarrow y + \rho (\hat Z - z),

and the jerks U = K^{-1} P^\top w of the last w. K depends on (dt, N, z_c, q, r, rho) only,
so M is formed once (through B = P^-1, well conditioned: :func:`operator`) and an iteration
is one N x N product and N projections: no factorisation per control step. The prox is the
exact penalty kappa dist(Z_i, S_i) (move towards the projection by at most kappa / rho).
Without jerk bounds
the cart-table preview can always hold the ZMP in the support over the horizon (the CoM then
diverges past it); the price is in the multipliers, about 0.9 per m/s of sideways CoM
velocity in single support (measured: 0.7, 1.6 and 7.1 at 1, 2 and 8 m/s). While they stay
below kappa the solution is the hard-constrained one; beyond, the constraint gives way (the
least weighted violation) and the multipliers stay bounded (|y_i| <= kappa), which keeps the
warm start of the next step usable.

Receding horizon: the first jerk is applied; (z, y) shifted by ``shift`` steps warm-start the
next solve. The iteration count is fixed (static): ``jit``- and ``vmap``-able, no branches.
Each solution reports its residuals (qpsolvers' way): the largest distance of the previewed
ZMP to the shrunk support (``violation``), the split's primal residual and the last
iteration's change of z.

Units: z_c, margin in m; q per m^2; r per (m/s^3)^2 (the ratio r / q in s^6, as linear_mpc's
r); rho, kappa in the units of q (rho per m^2, kappa per m).
"""

from __future__ import annotations

import dataclasses
from numbers import Integral
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import support
from ..errors import ConfigError, StateError, check_real
from ..linalg import spd_inverse, tril_inverse, true_float32
from ..preview import condensed_maps
from ..problem import check_concrete_scalar


@dataclasses.dataclass(frozen=True)
class ConstrainedMPCConfig:
    """Settings of the constrained linear MPC (static: hashable, compiled into the program).

    Attributes:
      zmp_weight: q, weight of the ZMP tracking error, per m^2 (>= 0; 0: trajectory-free).
      jerk_weight: r, weight of the jerks, per (m/s^3)^2 (> 0). With q = 1 the default is the
        linear MPC's r (``zmp_preview.r / zmp_preview.q_e``), so that the two plan alike
        wherever no constraint binds.
      margin: m, the support shrunk by this on every side (>= 0, below the sole's half-width).
      iterations: ADMM iterations per control step (1-10000). At the defaults 40 cold
        iterations reach the float64 optimum's first jerk to 1.6e-6 (relative) in float32;
        the trajectory-free scheme (q = 0) converges far slower (rho 0.03-0.1 and 300 or
        more: 1e-2 at 320), its dual spread over six decades
        (``experiments/constrained_mpc_convergence.py``, BENCHMARKS.md).
      rho: ADMM penalty, in the units of q (> 0); 1-3 best for q = 1 (the same table).
      relaxation: ADMM over-relaxation alpha, in (0, 2).
      penalty: kappa, the exact penalty on the distance to the support, in the units of q
        times m (> 0): the constraints hold exactly while the multipliers' norms stay below
        it (0.31 on the test states, 7.1 for a CoM at 8 m/s sideways in single support).
    """

    zmp_weight: float = 1.0
    jerk_weight: float = 1e-6
    margin: float = 0.01
    iterations: int = 40
    rho: float = 1.0
    relaxation: float = 1.6
    penalty: float = 10.0

    def __post_init__(self):
        def real(name, low, strict, high=None):
            check_real(f"constrained_mpc.{name}", getattr(self, name), low, high, low_open=strict)

        real("zmp_weight", 0.0, False)
        real("jerk_weight", 0.0, True)
        real("margin", 0.0, False, high=min(support.SOLE_HALF))
        real("rho", 0.0, True)
        real("relaxation", 0.0, True, high=2.0)
        real("penalty", 0.0, True)
        n = self.iterations
        if not (isinstance(n, Integral) and not isinstance(n, bool) and 1 <= n <= 10_000):
            raise ConfigError("constrained_mpc.iterations", n, "an integer in [1, 10000]")

    @property
    def half(self) -> tuple[float, float]:
        """Half-size of the shrunk sole rectangle, m."""
        return tuple(h - self.margin for h in support.SOLE_HALF)


class Operator(NamedTuple):
    """The solve's fixed matrices for (dt, N, z_c, q, r, rho).

    Px: shape=(N, 3), state to previewed ZMP; P: shape=(N, N), jerks to previewed ZMP;
    M: shape=(N, N), P K^-1 P^T; G: shape=(N, N), K^-1 P^T (the module docstring).
    """

    Px: jnp.ndarray
    P: jnp.ndarray
    M: jnp.ndarray
    G: jnp.ndarray


class State(NamedTuple):
    """ADMM state, the warm start of the next solve.

    z: shape=(N, 2), the split variable (the previewed ZMP, projected on the support), m;
    y: shape=(N, 2), its multipliers, in the units of q times m.
    """

    z: jnp.ndarray
    y: jnp.ndarray


class Solution(NamedTuple):
    """U: shape=(N, 2), jerks; zmp: shape=(N, 2), previewed ZMP F + P U; state: the ADMM
    state after the last iteration; violation: () m, max_i dist(zmp_i, shrunk S_i);
    r_prim: () m, max |zmp - z|; r_dual: () m, max |z - z_prev| of the last iteration."""

    U: jnp.ndarray
    zmp: jnp.ndarray
    state: State
    violation: jnp.ndarray
    r_prim: jnp.ndarray
    r_dual: jnp.ndarray


def operator(dt: float, n: int, z_c, g, cfg: ConstrainedMPCConfig, dtype=jnp.float32):
    """:class:`Operator` for the preview (dt, n) at CoM height z_c (m) and gravity g (either
    may be traced: a sweep over the CoM height).

    K = (q + rho) P^T P + r I has a condition number of 5.7e3 at the defaults (P's singular
    values span 6.6e-4 to 7.3e-2 at dt = 25 ms, N = 40), and M formed through its float32
    inverse is 8e-5 off (relative, max entry). P is lower triangular with the nonzero diagonal
    dt^3/6 - z_c dt / g, so with B = P^-1, M = P K^-1 P^T = ((q + rho) I + r B^T B)^-1, of
    condition 2.1 at the defaults, and G = K^-1 P^T = B M: in float32 both within 6e-7 of the
    float64 matrices.
    """
    check_real("constrained_mpc.dt", dt, 0.0, unit="s")
    if not (isinstance(n, Integral) and not isinstance(n, bool) and n >= 1):
        raise ConfigError("constrained_mpc.n", n, "an integer >= 1, preview steps")
    for name, v in (("z_c", z_c), ("g", g)):  # where concrete (a sweep may trace them)
        check_concrete_scalar(f"constrained_mpc.{name}", v, 0.0, allowed="a finite scalar > 0")
    m = condensed_maps(float(dt), int(n))
    k = jnp.asarray(z_c, dtype) / jnp.asarray(g, dtype)
    Px = jnp.asarray(m.x_pos, dtype) - k * jnp.asarray(m.x_acc, dtype)
    P = jnp.asarray(m.u_pos, dtype) - k * jnp.asarray(m.u_acc, dtype)
    hi = "highest"
    B = tril_inverse(P)
    s = cfg.zmp_weight + cfg.rho
    M = spd_inverse(s * jnp.eye(n, dtype=dtype) + cfg.jerk_weight * jnp.dot(B.T, B, precision=hi))
    return Operator(Px, P, M, jnp.dot(B, M, precision=hi))


def cold_start(n: int, dtype=jnp.float32) -> State:
    """No warm start: z = 0, y = 0 (the first solve of a rollout; its first iterations
    spend themselves on z)."""
    return State(jnp.zeros((n, 2), dtype), jnp.zeros((n, 2), dtype))


def shift(state: State, steps: int) -> State:
    """The warm start one solve ``steps`` preview steps later: rows shifted up, the last
    repeated (``steps = 0``: unchanged, for a planner period shorter than dt); 0 <= steps <= N."""
    n = state.z.shape[0]
    if not (isinstance(steps, int) and 0 <= steps <= n):
        raise ConfigError("constrained_mpc.shift.steps", steps, f"an integer in [0, N = {n}]")
    if steps == 0:
        return state

    def sh(x):
        return jnp.concatenate([x[steps:], jnp.repeat(x[-1:], steps, axis=0)], axis=0)

    return State(sh(state.z), sh(state.y))


def _check(op: Operator, c0, zmp_ref, seg_a, seg_d) -> None:
    n = op.P.shape[0]
    if np.shape(c0) != (3, 2):
        raise StateError("constrained_mpc.c0", np.shape(c0), "shape (3, 2): (pos, vel, acc) x axes")
    for name, v in (("zmp_ref", zmp_ref), ("support_a", seg_a), ("support_d", seg_d)):
        if np.shape(v) != (n, 2):
            raise StateError(f"constrained_mpc.{name}", np.shape(v), f"shape ({n}, 2), N = {n}")


def _prox(v, seg_a, seg_d, half, kappa_over_rho):
    """Exact-penalty prox: v moved towards its projection on S by at most kappa / rho."""
    q, dist = support.closest_point(v, seg_a, seg_d, half, xp=jnp)
    t = jnp.minimum(1.0, kappa_over_rho / jnp.maximum(dist, 1e-12))
    return v + t[:, None] * (q - v)


@true_float32
def solve(
    cfg: ConstrainedMPCConfig,
    op: Operator,
    c0: jnp.ndarray,
    zmp_ref: jnp.ndarray,
    seg_a: jnp.ndarray,
    seg_d: jnp.ndarray,
    warm: State | None = None,
) -> Solution:
    """``cfg.iterations`` ADMM iterations of the constrained linear MPC.

    Args:
      cfg: the settings (static); op: :func:`operator` for the same (dt, N, z_c, q, r, rho).
      c0: shape=(3, 2), measured CoM (pos, vel, acc) per axis.
      zmp_ref: shape=(N, 2), reference ZMP at steps 1..N (unused when q = 0).
      seg_a, seg_d: shape=(N, 2), the support at steps 1..N (:func:`jaxdmpc.support.segments`).
      warm: the previous solve's state (:func:`shift`-ed), default :func:`cold_start`.
    Bad shapes: :class:`StateError`.
    """
    _check(op, c0, zmp_ref, seg_a, seg_d)
    dtype = zmp_ref.dtype
    n = op.P.shape[0]
    hi = "highest"
    q, rho, alpha = cfg.zmp_weight, cfg.rho, cfg.relaxation
    k_rho = cfg.penalty / rho
    half = cfg.half
    F = jnp.dot(op.Px, jnp.asarray(c0, dtype), precision=hi)
    b = q * (zmp_ref - F) - rho * F
    st = cold_start(n, dtype) if warm is None else warm

    def body(_, carry):
        z, y, _ = carry
        Zt = F + jnp.dot(op.M, b + rho * z - y, precision=hi)
        Zh = alpha * Zt + (1.0 - alpha) * z
        zn = _prox(Zh + y / rho, seg_a, seg_d, half, k_rho)
        return zn, y + rho * (Zh - zn), z

    z, y, z_prev = jax.lax.fori_loop(0, cfg.iterations, body, (st.z, st.y, st.z))
    U = jnp.dot(op.G, b + rho * z - y, precision=hi)
    zmp = F + jnp.dot(op.P, U, precision=hi)
    _, dist = support.closest_point(zmp, seg_a, seg_d, half, xp=jnp)
    return Solution(
        U=U,
        zmp=zmp,
        state=State(z, y),
        violation=jnp.max(dist),
        r_prim=jnp.max(jnp.abs(zmp - z)),
        r_dual=jnp.max(jnp.abs(z - z_prev)),
    )


# m: a solve has converged when the split's primal residual and the last change of z are both
# below this, a tenth of a millimetre of ZMP (float32 resolves about 1e-7 m at these
# magnitudes; 40 cold iterations at the defaults reach 5e-6 m on the test states).
CONVERGED_TOL = 1e-4
# m: a plan whose previewed ZMP lies farther than this outside the shrunk support did not meet
# the constraints: holding them would have needed multipliers above the penalty (a state far
# outside what the support absorbs without a step, module docstring).
INFEASIBLE_TOL = 1e-3


def flags(sol: Solution) -> jnp.ndarray:
    """The planner flags of the closed loops, shape=(5,) bool, in the DMPC's columns:
    (converged, False, nonfinite, False, outside_support): converged within
    :data:`CONVERGED_TOL`; any non-finite jerk; the plan's ZMP more than
    :data:`INFEASIBLE_TOL` outside the shrunk support."""
    finite = jnp.all(jnp.isfinite(sol.U))
    converged = finite & (sol.r_prim <= CONVERGED_TOL) & (sol.r_dual <= CONVERGED_TOL)
    no = jnp.zeros((), bool)
    return jnp.stack([converged, no, ~finite, no, sol.violation > INFEASIBLE_TOL])
