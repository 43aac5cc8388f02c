r"""Metrics for the scaled projected gradient of the four subproblems (14).

The balance objective is, for a fixed height trajectory, a least-squares in the horizontal
jerks whose Hessian has a condition number above 1e6 (the divergent mode of the cart-table
model is seen mostly by H^u, omega_u / omega_b ~ 1e-4). A plain gradient step cannot converge
in the paper's "fewer than 30 iterations" on it; a step in the metric of the Gauss-Newton
curvature can. Each metric below is the Gauss-Newton Hessian of its subproblem's cost at the
first guess, computed once per solve from the condensed maps (:mod:`jaxdmpc.preview`):

* U  (13a): 2 omega_b J^T J + 2 omega_u I, J = diag(g + z''^0) P^pos - diag(z^0) P^acc.
* Theta (13a): 2 sum_j Omega_z,j^2 P_j^T P_j + 2 omega_b sum_axes K^T K,
  K = diag(p^r - c^0) P^acc + diag(c''^0) P^pos.
* Phi (13b): P^acc^T diag(kappa) P^acc, kappa the curvature of omega_s h^s in c''.
* V (13b): P^acc^T diag(kappa_v) P^acc + 2 omega_v I, kappa_v that of omega_s h^s in z''.

For ``scheme="admm"`` each metric gains rho on its coupled entries. The same matrices give the
dual step S = ([M_U^-1]_nn + [M_Phi^-1]_nn)^-1 (and likewise for theta), the Newton step of the
dual function when the subproblems are quadratic. A small Tikhonov term (``JITTER`` times the
mean diagonal, :mod:`jaxdmpc.linalg`) keeps each metric positive definite.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from .linalg import spd_inverse
from .objectives import friction_ratio_sq
from .preview import Trajectory, condensed_maps


class Metrics(NamedTuple):
    """Factored metrics and dual steps.

    The balance metric [[A, 0, B_x], [0, A, B_y], [B_x^T, B_y^T, C]] over (U_x, U_y, Theta) is
    kept as the inverses of A and of its Schur complement S = C - sum B^T A^-1 B, so that a
    direction costs a few n_b x n_b products; the slippage metric is block diagonal (Phi_x,
    Phi_y share M_P).

    The inverses are formed once per refresh (:func:`jaxdmpc.linalg.spd_inverse`), so that
    each iteration's directions are matrix-vector products.

    Attributes:
      iA: shape=(n_b, n_b), A^-1. AiB: shape=(2, n_b, n_b), A^-1 B_x and A^-1 B_y.
      B: shape=(2, n_b, n_b), B_x and B_y. iS: shape=(n_b, n_b), S^-1.
      iP: shape=(n_s, n_s), M_P^-1. iV: shape=(n_s, n_s), M_V^-1.
      S_phi: shape=(n, n), dual step for phi. S_theta: shape=(n, n), for theta (both zero
        for ``scheme="admm"``, whose dual step is rho).
    """

    iA: jnp.ndarray
    AiB: jnp.ndarray
    B: jnp.ndarray
    iS: jnp.ndarray
    iP: jnp.ndarray
    iV: jnp.ndarray
    S_phi: jnp.ndarray
    S_theta: jnp.ndarray


def _dot(a, b):
    return jnp.dot(a, b, precision="highest")


_spd_inverse = spd_inverse


def _couple(n_total: int, n: int, rho, dtype):
    d = jnp.concatenate([jnp.ones(n, dtype), jnp.zeros(n_total - n, dtype)])
    return jnp.diag(rho * d)


def slippage_curvature(c_acc, z_acc, mu, g):
    """Curvatures of h^s in c'' (isotropic bound) and in z'', shape=(n,) each."""
    s = g + z_acc
    r = jnp.clip(friction_ratio_sq(c_acc, z_acc, mu, g), 0.0, 0.99)
    one_m = 1.0 - r
    k_c = 2.0 / (mu * mu * s * s * one_m) + 4.0 * r / (mu * mu * s * s * one_m**2)
    q = r * s * s  # ||c''||^2 / mu^2
    k_z = 6.0 * q / (s**4 * one_m) + 4.0 * q * q / (s**6 * one_m**2)
    return k_c, k_z


def height_tracking_hessian(cfg, p) -> jnp.ndarray:
    """Hessian of H^z_{n_b} in Theta (constant), shape=(n_b, n_b)."""
    w = p.weights
    m = condensed_maps(cfg.dt, cfg.n_b)
    Ps = [jnp.asarray(x, p.c0.dtype) for x in (m.u_pos, m.u_vel, m.u_acc)]
    return sum(2 * w.Omega_z[j] ** 2 * _dot(P.T, P) for j, P in enumerate(Ps))


def balance_blocks(cfg, p, c: Trajectory, z: Trajectory, Hz):
    """Gauss-Newton Hessian blocks (A, (B_x, B_y), C) of G^b in (U_x, U_y, Theta).

    G^b is a nonlinear least squares: omega_b ||r||^2 + omega_u ||U||^2 + ||Omega_z dz||^2 with
    r_i = (g + z''_i)(p^r_i - c_i) + z_i c''_i. Its Jacobian blocks are
    dr/dU = -(g + z'') P^pos + z P^acc (the same for both axes) and
    dr_ax/dTheta = (p^r_ax - c_ax) P^acc + c''_ax P^pos.
    """
    w = p.weights
    dtype = p.c0.dtype
    nb = cfg.n_b
    m = condensed_maps(cfg.dt, nb)
    Pp, Pa = (jnp.asarray(x, dtype) for x in (m.u_pos, m.u_acc))
    J = -(w.gravity + z.acc)[:, None] * Pp + z.pos[:, None] * Pa
    A = 2 * w.omega_b * _dot(J.T, J) + 2 * w.omega_u * jnp.eye(nb, dtype=dtype)
    C = Hz
    Bs = []
    for ax in range(2):
        K = (p.zmp_ref[:nb, ax] - c.pos[:, ax])[:, None] * Pa + c.acc[:, ax][:, None] * Pp
        C = C + 2 * w.omega_b * _dot(K.T, K)
        Bs.append(2 * w.omega_b * _dot(J.T, K))
    return A, jnp.stack(Bs), C


def slippage_blocks(cfg, p, c: Trajectory, z: Trajectory):
    """Curvature metrics (M_P, M_V) of G^s in Phi (each axis) and V, shape=(n_s, n_s) each."""
    w = p.weights
    ns = cfg.n_s
    Pa = jnp.asarray(condensed_maps(cfg.dt, ns).u_acc, p.c0.dtype)
    k_c, k_z = slippage_curvature(c.acc, z.acc, w.mu, w.gravity)
    M_P = _dot(Pa.T, (w.omega_s * k_c)[:, None] * Pa)
    M_V = _dot(Pa.T, (w.omega_s * k_z)[:, None] * Pa) + 2 * w.omega_v * jnp.eye(ns, dtype=Pa.dtype)
    return M_P, M_V


def build(
    cfg, p, c_b: Trajectory, z_b: Trajectory, c_s: Trajectory, z_s: Trajectory, rho, Hz
) -> Metrics:
    """Metrics at an iterate: previews of (U, Theta) over n_b and (Phi, V) over n_s."""
    dtype = p.c0.dtype
    nb, ns, n = cfg.n_b, cfg.n_s, cfg.n_couple
    if cfg.preconditioner == "none":
        A, B, C = jnp.eye(nb, dtype=dtype), jnp.zeros((2, nb, nb), dtype), jnp.eye(nb, dtype=dtype)
        M_P, M_V = jnp.eye(ns, dtype=dtype), jnp.eye(ns, dtype=dtype)
    else:
        A, B, C = balance_blocks(cfg, p, c_b, z_b, Hz)
        M_P, M_V = slippage_blocks(cfg, p, c_s, z_s)
    if cfg.scheme == "admm":
        A, C = A + _couple(nb, n, rho, dtype), C + _couple(nb, n, rho, dtype)
        M_P, M_V = M_P + _couple(ns, n, rho, dtype), M_V + _couple(ns, n, rho, dtype)
    iA = _spd_inverse(A)
    AiB = jnp.stack([_dot(iA, B[ax]) for ax in range(2)])
    S = C - sum(_dot(B[ax].T, AiB[ax]) for ax in range(2))
    iS = _spd_inverse(S)
    iP, iV = _spd_inverse(M_P), _spd_inverse(M_V)
    if cfg.scheme == "admm":
        S_phi = S_theta = jnp.zeros((n, n), dtype)
    else:
        # n x n blocks of the inverse metrics: the dual step is their harmonic sum's inverse.
        iU = sum(iA[:n, :n] + _dot(AiB[ax][:n], _dot(iS, AiB[ax][:n].T)) for ax in range(2))
        iU = 0.5 * iU
        S_phi = _spd_inverse(iU + iP[:n, :n])
        S_theta = _spd_inverse(iS[:n, :n] + iV[:n, :n])
    return Metrics(iA, AiB, B, iS, iP, iV, S_phi, S_theta)


def balance_direction(m: Metrics, gU: jnp.ndarray, gT: jnp.ndarray):
    """-M_b^-1 (gU, gT) by block elimination; gU shape=(n_b, 2), gT shape=(n_b,)."""
    a = _dot(m.iA, gU)  # (n_b, 2): A^-1 g_x, A^-1 g_y
    rhs = gT - sum(_dot(m.B[ax].T, a[:, ax]) for ax in range(2))
    dT = _dot(m.iS, rhs)
    dU = a - jnp.stack([_dot(m.AiB[ax], dT) for ax in range(2)], axis=-1)
    return -dU, -dT


def slippage_direction(m: Metrics, gP: jnp.ndarray, gV: jnp.ndarray):
    """-M_s^-1 (gP, gV); gP shape=(n_s, 2), gV shape=(n_s,)."""
    return -_dot(m.iP, gP), -_dot(m.iV, gV)
