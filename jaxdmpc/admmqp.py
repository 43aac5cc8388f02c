r"""ADMM QP solver for the whole-body QP: one factorisation per QP, warm-startable.

Solves :math:`\min_x \tfrac12 x^\top Q x + c^\top x` subject to :math:`l \le Cx \le u`
(:func:`solve_box`; rows with :math:`l_i = u_i` are equalities), or the QP of
:class:`jaxdmpc.wbc.QP`, :math:`Ax = b,\; Gx \le h`, written so with :math:`C = [A; G]`
(:func:`solve_qp`), by the ADMM of OSQP (Stellato et
al. 2020, Algorithm 1) with :math:`\sigma = 0` (:math:`Q` is positive definite on the whole
space here: the whole-body QP regularises every variable), step :math:`\rho` per row
(``EQ_SCALE`` times larger on equality rows, OSQP's rule) and over-relaxation
:math:`\alpha`. Since :math:`\rho` is fixed, the KKT matrix :math:`Q + C^\top R C` is
factored once per QP, and each iteration is the matrix-vector product
:math:`z \mapsto C K^{-1} C^\top w` (precomputed as one square matrix, a row and a column
per row of :math:`C`) and a clip: no factorisation inside the loop, which the interior
point of :mod:`jaxdmpc.ipqp` needs at every iteration.

Why beside the interior point. On an H100 the whole-body QP is three quarters of a closed-loop
period and a batched 56-row Cholesky per interior-point iteration is its cost (BENCHMARKS.md,
profile of 2026-12-16: 42.4 ms per batched call at batch 8192; 50 ADMM iterations 17.9 ms).
ADMM converges slowly from a cold start but the closed loop's QPs change little between 2 ms
steps: it is started from the previous step's constraint values and multipliers (``warm``).
On the QPs of the whole-body controller since it plans with MuJoCo's Euler inertia
M + dt diag(D) (2026-12-17), 50 warm iterations leave joint accelerations 7.3e-3 of
quadprog's (relative to the largest; corner forces 2.0e-2 F0, inequalities violated by
4.4e-4), above the closed-loop tests' 2e-3, and no (rho, ``EQ_SCALE``) tried reaches it
(``experiments/wbc_admm_accuracy.py``; BENCHMARKS.md). Before that change the same
iterations gave 2.0e-3. ``WBCConfig(solver="admm")``; not the default.
The whole-body QP reaches :func:`solve_box` through :func:`jaxdmpc.wbc.admm_form`, which
writes each torque limit as one two-sided row (90 rows, where ``[A; G]`` has 122): each
iteration reads the iteration matrix (rows squared entries), the loop's memory traffic, so
fewer rows are faster.

Pure JAX, fixed iteration count and static shapes: ``jit``- and ``vmap``-able. On the CPU,
batched Cholesky is the deadlock of ``DESIGN.md``, as for the other solvers
(``jaxdmpc.batching``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from .linalg import true_float32

EQ_SCALE = 1e3  # rho on equality rows relative to inequality rows (OSQP's choice)


class ADMMResult(NamedTuple):
    """x: (n,) primal solution; z: constraint values C x projected on [l, u], one per row of
    C in C's order (:func:`solve_qp`: (m + p,), equalities first); y: the multipliers, alike;
    r_prim: () max |C x - z|; r_dual: () max |Q x + c + C^T y|. ``(z, y)`` is the warm start
    of the next solve."""

    x: jnp.ndarray
    z: jnp.ndarray
    y: jnp.ndarray
    r_prim: jnp.ndarray
    r_dual: jnp.ndarray


def cold_start(m: int, p: int = 0, dtype=jnp.float32):
    """The ``warm`` argument equivalent to no warm start: zero constraint values and
    multipliers, shape (m + p,) each (:func:`solve_qp`'s m equality and p inequality rows;
    for :func:`solve_box`, m its rows of C)."""
    return jnp.zeros((m + p,), dtype), jnp.zeros((m + p,), dtype)


@true_float32
def solve_box(Q, c, C, lo, hi, iters: int = 50, rho: float = 0.1, alpha: float = 1.6,
              warm=None) -> ADMMResult:  # fmt: skip
    """``iters`` ADMM iterations on ``min ½xᵀQx + cᵀx  s.t.  lo <= Cx <= hi`` (OSQP's form:
    rows with ``lo == hi`` are equalities, ``±inf`` bounds are absent); ``warm = (z, y)``
    from a previous solve of the same shapes, default zeros."""
    dtype = Q.dtype
    nc = C.shape[0]
    r = jnp.where(lo == hi, EQ_SCALE * rho, rho).astype(dtype)
    K = 0.5 * (Q + Q.T) + C.T @ (r[:, None] * C)
    Lk = jsl.cho_factor(K)
    P = jsl.cho_solve(Lk, C.T)  # K^-1 C^T, (n, nc)
    a = -jsl.cho_solve(Lk, c)  # K^-1 (-c)
    M = C @ P
    ca = C @ a
    z, y = cold_start(nc, dtype=dtype) if warm is None else warm

    def body(_, st):
        z, y, wbar = st
        w = r * z - y
        zt = ca + M @ w  # C x~ with x~ = K^-1 (-c + C^T w)
        zr = alpha * zt + (1 - alpha) * z
        zn = jnp.clip(zr + y / r, lo, hi)
        return zn, y + r * (zr - zn), alpha * w + (1 - alpha) * wbar

    z, y, wbar = jax.lax.fori_loop(0, iters, body, (z, y, r * z - y))
    x = a + P @ wbar
    r_prim = jnp.max(jnp.abs(C @ x - z))
    r_dual = jnp.max(jnp.abs(Q @ x + c + C.T @ y))
    return ADMMResult(x, z, y, r_prim, r_dual)


def solve_qp(Q, c, A, b, G, h, iters: int = 50, rho: float = 0.1, alpha: float = 1.6,
             warm=None) -> ADMMResult:  # fmt: skip
    """``iters`` ADMM iterations on the QP ``Ax = b, Gx <= h`` (one row per constraint:
    :func:`solve_box` with ``C = [A; G]``); ``warm = (z, y)`` from a previous solve (of a
    QP of the same shapes), default :func:`cold_start`."""
    dtype = Q.dtype
    p = G.shape[0]
    C = jnp.concatenate([A, G], 0)
    lo = jnp.concatenate([b, jnp.full((p,), -jnp.inf, dtype)])
    hi = jnp.concatenate([b, h])
    return solve_box(Q, c, C, lo, hi, iters=iters, rho=rho, alpha=alpha, warm=warm)
