r"""Linear MPC of Wieber 2006, unconstrained, in closed form.

Cart-table model at constant CoM height z_c: ZMP p_i = c_i - (z_c / g) c''_i, with the jerk
preview of :mod:`jaxdmpc.preview`. Over N steps,

.. math::

    \min_U \; \tfrac12 \sum_{i=1}^N \|p_i - p^r_i\|^2 + \tfrac{r}{2} \sum_{i=0}^{N-1} \|u_i\|^2
    \;\Rightarrow\; U^* = -(P^T P + r I)^{-1} P^T (P_x \hat c_k - P^r),

with P = P^{pos}_u - (z_c/g) P^{acc}_u and P_x likewise (one matrix for both axes). Applied in
receding horizon (first jerk only) it is Wieber 2006's restatement of Kajita's preview control
as a finite-horizon linear MPC (ZMP tracking, no integral action), the "unconstrained
implementation of the ZMP Preview Control as described in [2]" that the paper compares its
DMPC against (section V.A). It is not Wieber's trajectory-free scheme, which tracks no ZMP
reference and keeps the ZMP inside the support by constraints (a QP): this one's previewed
ZMP can leave the sole. With r = omega_u / (omega_b g^2) it minimises G^b at constant height,
which makes it the DMPC's first guess (section III.C: "an admissible initial guess can be
derived from an unconstrained implementation of a ZMP Preview controller").

Units: z_c in m, r in (m / (m/s^3))^2 = s^6.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..errors import StateError, check_real
from ..linalg import spd_solve
from ..preview import condensed_maps, integrator
from ..problem import check_concrete_scalar


class LinearMPCSolution(NamedTuple):
    """Attributes:
    U: shape=(N, 2), optimal jerks.
    zmp: shape=(N, 2), previewed ZMP.
    """

    U: jnp.ndarray
    zmp: jnp.ndarray


def zmp_maps(dt: float, n: int, z_c, g, dtype=jnp.float32):
    """(P_x (n, 3), P (n, n)) mapping (state, jerks) to the previewed cart-table ZMP."""
    m = condensed_maps(float(dt), int(n))
    k = jnp.asarray(z_c, dtype) / jnp.asarray(g, dtype)
    Px = jnp.asarray(m.x_pos, dtype) - k * jnp.asarray(m.x_acc, dtype)
    Pu = jnp.asarray(m.u_pos, dtype) - k * jnp.asarray(m.u_acc, dtype)
    return Px, Pu


def _check(dt, c0, zmp_ref, z_c, r, g) -> None:
    """dt (static) and shapes always; z_c, r, g only where concrete (under jit they are
    traced)."""
    check_real("linear_mpc.dt", dt, 0.0, unit="s")
    if np.shape(c0) != (3, 2):
        raise StateError("linear_mpc.c0", np.shape(c0), "shape (3, 2): (pos, vel, acc) x axes")
    if np.ndim(zmp_ref) != 2 or np.shape(zmp_ref)[1] != 2 or np.shape(zmp_ref)[0] < 1:
        raise StateError("linear_mpc.zmp_ref", np.shape(zmp_ref), "shape (N, 2), N >= 1")
    for name, v, strict, allowed in (("z_c", z_c, True, "> 0, m"), ("r", r, False, ">= 0"),
                                     ("g", g, True, "> 0, m/s^2")):  # fmt: skip
        check_concrete_scalar(f"linear_mpc.{name}", v, 0.0, strict=strict, error=StateError,
                              allowed=f"a finite scalar {allowed}")  # fmt: skip


def solve(dt: float, c0: jnp.ndarray, zmp_ref: jnp.ndarray, z_c, r, g=9.81) -> LinearMPCSolution:
    """Closed-form unconstrained linear MPC.

    Args:
      dt: sampling period, s (static).
      c0: shape=(3, 2), measured CoM (pos, vel, acc) per axis.
      zmp_ref: shape=(N, 2), reference ZMP at steps 1..N.
      z_c: CoM height, m (> 0). r: jerk weight relative to the ZMP error weight (>= 0). g:
        gravity (> 0). Bad shapes, and bad values where concrete: :class:`StateError`.
    """
    _check(dt, c0, zmp_ref, z_c, r, g)
    zmp_ref = jnp.asarray(zmp_ref)
    n = zmp_ref.shape[0]
    # never an integer design (an int32 reference cast z_c and the maps to integers: NaN
    # jerks): the reference's float type, float32 at the least
    dtype = jnp.result_type(zmp_ref.dtype, jnp.float32)
    zmp_ref = zmp_ref.astype(dtype)
    Px, P = zmp_maps(dt, n, z_c, g, dtype)
    hi = "highest"
    free = jnp.dot(Px, jnp.asarray(c0, dtype), precision=hi)  # (n, 2)
    H = jnp.dot(P.T, P, precision=hi) + jnp.asarray(r, dtype) * jnp.eye(n, dtype=dtype)
    rhs = -jnp.dot(P.T, free - zmp_ref, precision=hi)
    U = spd_solve(H, rhs)
    return LinearMPCSolution(U, free + jnp.dot(P, U, precision=hi))


class LinearMPCState(NamedTuple):
    """Receding-horizon state: x shape=(3, 2) CoM (pos, vel, acc) per axis."""

    x: jnp.ndarray


def step(dt: float, state: LinearMPCState, zmp_ref: jnp.ndarray, z_c, r, g=9.81):
    """One receding-horizon step: solve, apply the first jerk. Returns ``(next_state, u,
    zmp)``: u shape=(2,) the jerk applied; zmp shape=(2,) the ZMP of ``next_state`` (step 1,
    the one compared with ``zmp_ref[0]``, as in :func:`solve`; :func:`jaxdmpc.baselines.
    zmp_preview.step` returns the current state's instead, its window starting at step 0)."""
    sol = solve(dt, state.x, zmp_ref, z_c, r, g)
    A, B = integrator(dt)
    dtype = state.x.dtype
    u = sol.U[0]
    x = jnp.dot(jnp.asarray(A, dtype), state.x, precision="highest")
    x = x + jnp.asarray(B, dtype)[:, None] * u[None, :]
    zmp = x[0] - (z_c / g) * x[2]
    return LinearMPCState(x), u, zmp
