"""Two candidate solvers for the whole-body QP, timed against qpax by profile_closed_loop.py.

Reproduces no paper figure; issue 5's question "which QP solver is fastest on the GPU".
Both solve ``min ½xᵀQx + cᵀx  s.t.  Ax = b, Gx <= h`` (qpax's form, :class:`jaxdmpc.wbc.QP`):

* :func:`nullspace_ip`: the equalities eliminated once (QR of Aᵀ), then a Mehrotra
  predictor-corrector interior point on the reduced inequality-only QP: one Cholesky of
  n - m rows a iteration (qpax: two, of n and m rows, and an m-column solve).
* :func:`admm`: OSQP-style ADMM in the constraint space: one factorisation a QP, then each
  iteration one matrix-vector product of the constraint count; warm-startable.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

FLOOR = 3.5e-4  # sqrt(float32 eps): slacks and duals floored at each iteration


def _step_to_boundary(v, dv):
    return jnp.minimum(1.0, jnp.min(jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), 1.0)))


def nullspace_ip(Q, c, A, b, G, h, iters: int = 12):
    """(x, s, z, y) of the QP after ``iters`` Mehrotra iterations on the null space of A."""
    m = A.shape[0]
    Qf, R = jnp.linalg.qr(A.T, mode="complete")
    Y, Z, R1 = Qf[:, :m], Qf[:, m:], R[:m]
    xp = Y @ jsl.solve_triangular(R1.T, b, lower=True)
    Q = 0.5 * (Q + Q.T)
    Hr = Z.T @ Q @ Z
    gr = Z.T @ (Q @ xp + c)
    Gr = G @ Z
    hr = h - G @ xp
    L0 = jsl.cho_factor(Hr + Gr.T @ Gr)
    u = jsl.cho_solve(L0, -gr + Gr.T @ hr)
    r0 = Gr @ u - hr
    s = jnp.where(jnp.max(r0) < 0, -r0, -r0 + 1.0 + jnp.max(r0))  # CVXOPT's start
    z = jnp.where(jnp.min(r0) <= 0, r0 + 1.0 - jnp.min(r0), r0)
    p = s.shape[0]

    def body(_, st):
        u, s, z = st
        s, z = jnp.maximum(s, FLOOR), jnp.maximum(z, FLOOR)  # as qpax: f32 Cholesky stays sane
        sf, zf = s, z
        rd = Hr @ u + gr + Gr.T @ z
        rp = Gr @ u + s - hr
        W = zf / sf
        L = jsl.cho_factor(Hr + Gr.T @ (W[:, None] * Gr))

        def newton(rc):
            du = jsl.cho_solve(L, -rd - Gr.T @ ((zf * rp - rc) / sf))
            ds = -rp - Gr @ du
            return du, ds, (-rc - zf * ds) / sf

        _, ds_a, dz_a = newton(s * z)
        a = jnp.minimum(_step_to_boundary(s, ds_a), _step_to_boundary(z, dz_a))
        mu = jnp.dot(s, z) / p
        sigma = (jnp.dot(s + a * ds_a, z + a * dz_a) / jnp.dot(s, z)) ** 3
        du, ds, dz = newton(s * z + ds_a * dz_a - sigma * mu)
        a = 0.99 * jnp.minimum(_step_to_boundary(s, ds), _step_to_boundary(z, dz))
        return u + a * du, s + a * ds, z + a * dz

    u, s, z = jax.lax.fori_loop(0, iters, body, (u, s, z))
    x = xp + Z @ u
    y = -jsl.solve_triangular(R1, Y.T @ (Q @ x + c + G.T @ z))
    return x, s, z, y


def admm(Q, c, A, b, G, h, iters: int = 50, rho: float = 0.1, alpha: float = 1.6, warm=None):
    """(x, z, y) after ``iters`` OSQP iterations (sigma = 0: Q is positive definite here);
    ``warm`` = (z, y) of a previous solve (constraint values and multipliers)."""
    m = A.shape[0]
    C = jnp.concatenate([A, G], 0)
    nc = C.shape[0]
    r = jnp.where(jnp.arange(nc) < m, 1e3 * rho, rho).astype(Q.dtype)
    lo = jnp.concatenate([b, jnp.full((nc - m,), -jnp.inf, Q.dtype)])
    hi = jnp.concatenate([b, h])
    K = 0.5 * (Q + Q.T) + C.T @ (r[:, None] * C)
    Lk = jsl.cho_factor(K)
    P = jsl.cho_solve(Lk, C.T)  # K^-1 C^T
    a = -jsl.cho_solve(Lk, c)
    M = C @ P
    ca = C @ a
    z, y = (jnp.zeros((nc,), Q.dtype), jnp.zeros((nc,), Q.dtype)) if warm is None else warm

    def body(_, st):
        z, y, wbar = st
        w = r * z - y
        zt = ca + M @ w
        zr = alpha * zt + (1 - alpha) * z
        zn = jnp.clip(zr + y / r, lo, hi)
        return zn, y + r * (zr - zn), alpha * w + (1 - alpha) * wbar

    z, y, wbar = jax.lax.fori_loop(0, iters, body, (z, y, r * z - y))
    return a + P @ wbar, z, y
