"""Two candidate solvers for the whole-body QP, timed against qpax by profile_closed_loop.py.

Reproduces no paper figure; issue 5's question "which QP solver is fastest on the GPU".
Both solve ``min ½xᵀQx + cᵀx  s.t.  Ax = b, Gx <= h`` (qpax's form, :class:`jaxdmpc.wbc.QP`):

* :func:`jaxdmpc.ipqp.solve_qp`: the equalities eliminated once (QR of Aᵀ), then a Mehrotra
  predictor-corrector interior point on the reduced inequality-only QP: one Cholesky of
  n - m rows a iteration (qpax: two, of n and m rows, and an m-column solve). Adopted: it
  now lives in :mod:`jaxdmpc.ipqp` (``WBCConfig(solver="nullspace")``), imported here.
* :func:`admm`: OSQP-style ADMM in the constraint space: one factorisation a QP, then each
  iteration one matrix-vector product of the constraint count; warm-startable.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from jaxdmpc.ipqp import solve_qp as nullspace_ip

__all__ = ["admm", "nullspace_ip"]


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
