r"""Metrics for the scaled projected gradient of the four subproblems (14).

The balance objective is, for a fixed height trajectory, a least-squares in the horizontal
jerks whose Hessian has a condition number above 1e8 (the divergent mode of the cart-table
model is seen only by H^u, omega_u / omega_b = 1e-6). A plain gradient step cannot converge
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
mean diagonal) keeps each metric positive definite.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .objectives import friction_ratio_sq
from .preview import Trajectory, condensed_maps

JITTER = 1e-7  # relative to the mean diagonal; float32 Cholesky of 40x40 stays accurate.


class Metrics(NamedTuple):
    """Inverse metrics and dual steps.

    Attributes:
      inv_b: shape=(3 n_b, 3 n_b), inverse metric of (U_x, U_y, Theta) stacked.
      inv_s: shape=(3 n_s, 3 n_s), inverse metric of (Phi_x, Phi_y, V) stacked.
      S_phi: shape=(n, n), dual step for phi (both axes). S_theta: shape=(n, n), for theta.
    """

    inv_b: jnp.ndarray
    inv_s: jnp.ndarray
    S_phi: jnp.ndarray
    S_theta: jnp.ndarray


def _dot(a, b):
    return jnp.dot(a, b, precision="highest")


def _spd_inverse(M: jnp.ndarray) -> jnp.ndarray:
    n = M.shape[0]
    M = 0.5 * (M + M.T)
    M = M + JITTER * jnp.trace(M) / n * jnp.eye(n, dtype=M.dtype)
    L = jnp.linalg.cholesky(M)
    return jax.scipy.linalg.cho_solve((L, True), jnp.eye(n, dtype=M.dtype))


def _couple_penalty(n_total: int, n: int, rho, dtype):
    d = jnp.concatenate([jnp.ones(n, dtype), jnp.zeros(n_total - n, dtype)])
    return jnp.diag(jnp.tile(rho * d, 3))


def slippage_curvature(c_acc, z_acc, mu, g):
    """Curvatures of h^s in c'' (isotropic bound) and in z'', shape=(n,) each."""
    s = g + z_acc
    r = jnp.clip(friction_ratio_sq(c_acc, z_acc, mu, g), 0.0, 0.99)
    one_m = 1.0 - r
    k_c = 2.0 / (mu * mu * s * s * one_m) + 4.0 * r / (mu * mu * s * s * one_m**2)
    q = r * s * s  # ||c''||^2 / mu^2
    k_z = 6.0 * q / (s**4 * one_m) + 4.0 * q * q / (s**6 * one_m**2)
    return k_c, k_z


def balance_gauss_newton(cfg, p, c: Trajectory, z: Trajectory) -> jnp.ndarray:
    """Gauss-Newton Hessian of G^b in (U_x, U_y, Theta), shape=(3 n_b, 3 n_b).

    G^b is a nonlinear least squares: omega_b ||r||^2 + omega_u ||U||^2 + ||Omega_z dz||^2 with
    r_i = (g + z''_i)(p^r_i - c_i) + z_i c''_i. Its Jacobian blocks are
    dr/dU = -(g + z'') P^pos + z P^acc (the same for both axes) and
    dr_ax/dTheta = (p^r_ax - c_ax) P^acc + c''_ax P^pos.
    """
    w = p.weights
    dtype = p.c0.dtype
    nb = cfg.n_b
    m = condensed_maps(cfg.dt, nb)
    Pp, Pv, Pa = (jnp.asarray(x, dtype) for x in (m.u_pos, m.u_vel, m.u_acc))
    g = w.gravity
    J = -(g + z.acc)[:, None] * Pp + z.pos[:, None] * Pa
    A = 2 * w.omega_b * _dot(J.T, J) + 2 * w.omega_u * jnp.eye(nb, dtype=dtype)
    C = sum(2 * w.Omega_z[j] ** 2 * _dot(P.T, P) for j, P in enumerate((Pp, Pv, Pa)))
    Bs = []
    for ax in range(2):
        K = (p.zmp_ref[:nb, ax] - c.pos[:, ax])[:, None] * Pa + c.acc[:, ax][:, None] * Pp
        C = C + 2 * w.omega_b * _dot(K.T, K)
        Bs.append(2 * w.omega_b * _dot(J.T, K))
    Z = jnp.zeros_like(A)
    return jnp.block([[A, Z, Bs[0]], [Z, A, Bs[1]], [Bs[0].T, Bs[1].T, C]])


def slippage_metric(cfg, p, c: Trajectory, z: Trajectory) -> jnp.ndarray:
    """Curvature metric of G^s in (Phi_x, Phi_y, V), shape=(3 n_s, 3 n_s), block diagonal."""
    w = p.weights
    dtype = p.c0.dtype
    ns = cfg.n_s
    Pa = jnp.asarray(condensed_maps(cfg.dt, ns).u_acc, dtype)
    k_c, k_z = slippage_curvature(c.acc, z.acc, w.mu, w.gravity)
    M_P = _dot(Pa.T, (w.omega_s * k_c)[:, None] * Pa)
    M_V = _dot(Pa.T, (w.omega_s * k_z)[:, None] * Pa) + 2 * w.omega_v * jnp.eye(ns, dtype=dtype)
    Z = jnp.zeros_like(M_P)
    return jnp.block([[M_P, Z, Z], [Z, M_P, Z], [Z, Z, M_V]])


def build(
    cfg, p, c_b: Trajectory, z_b: Trajectory, c_s: Trajectory, z_s: Trajectory, rho
) -> Metrics:
    """Metrics at an iterate: previews of (U, Theta) over n_b and (Phi, V) over n_s."""
    dtype = p.c0.dtype
    nb, ns, n = cfg.n_b, cfg.n_s, cfg.n_couple
    if cfg.preconditioner == "none":
        M_b, M_s = jnp.eye(3 * nb, dtype=dtype), jnp.eye(3 * ns, dtype=dtype)
    else:
        M_b = balance_gauss_newton(cfg, p, c_b, z_b)
        M_s = slippage_metric(cfg, p, c_s, z_s)
    if cfg.scheme == "admm":
        M_b = M_b + _couple_penalty(nb, n, rho, dtype)
        M_s = M_s + _couple_penalty(ns, n, rho, dtype)
    inv_b, inv_s = _spd_inverse(M_b), _spd_inverse(M_s)
    iU = 0.5 * (inv_b[:n, :n] + inv_b[nb : nb + n, nb : nb + n])
    iT = inv_b[2 * nb : 2 * nb + n, 2 * nb : 2 * nb + n]
    iP = 0.5 * (inv_s[:n, :n] + inv_s[ns : ns + n, ns : ns + n])
    iV = inv_s[2 * ns : 2 * ns + n, 2 * ns : 2 * ns + n]
    return Metrics(inv_b, inv_s, _spd_inverse(iU + iP), _spd_inverse(iT + iV))
