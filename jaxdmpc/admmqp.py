r"""ADMM QP solver for the whole-body QP: one factorisation per QP, warm-startable.

:func:`solve_box` solves :math:`\min_x \tfrac12 x^\top Q x + c^\top x` subject to
:math:`l \le Cx \le u` (rows with :math:`l_i = u_i` are equalities) by the ADMM of OSQP
(Stellato et al. 2020, Algorithm 1) with :math:`\sigma = 0` (:math:`Q` is positive definite
here: the whole-body QP regularises every variable), step :math:`\rho` per row (``EQ_SCALE``
times larger on equality rows, OSQP's rule) and over-relaxation :math:`\alpha`. Since
:math:`\rho` is fixed, the KKT matrix :math:`Q + C^\top R C` is factored once per QP, and
each iteration is the matrix-vector product :math:`z \mapsto C K^{-1} C^\top w`
(precomputed as one square matrix, a row and a column per row of :math:`C`) and a clip: no
factorisation inside the loop, which the interior point of :mod:`jaxdmpc.ipqp` needs at
every iteration. :math:`K^{-1}` is had by the inverse of K's Cholesky factor or, on CUDA
(``factor``, ``wbc.factor``), as K's explicit inverse by the Pallas kernel of
:mod:`jaxdmpc.gpu_inverse`, without a Tikhonov term (it would move the fixed point).

Equalities on the null space. :func:`solve_eq_box` (and :func:`solve_qp`, qpax's form
:math:`Ax = b,\; Gx \le h`) eliminates :math:`Ax = b` first, as the interior point does
(:func:`jaxdmpc.ipqp.null_space`: :math:`x = x_p + Zu`), and runs :func:`solve_box` on
:math:`u` with the inequality rows :math:`CZ` alone. This is the whole-body QP's
``solver="admm"``. Why: with the equalities as rows of :math:`C` (OSQP's way; the library's
form until 2026-12-17, 90 rows, each torque limit one two-sided row; :func:`solve_stacked`
is the one before it, 122 one-sided rows) their step is ``EQ_SCALE`` :math:`\rho` and the
float32 Cholesky of :math:`K` then floors the error. On the whole-body QP since it plans
with MuJoCo's Euler inertia (2026-12-17), the 90-row form's cold 400 and 2000 iterations
both stopped 3.3e-3 from quadprog's joint accelerations, and
50 warm ones 7.3e-3, whatever (rho, ``EQ_SCALE``); the same loop with a float64 setup
reached 7.8e-6. On the null space, at rho 0.03, 40 warm iterations leave 6.5e-5 (corner
forces 1.8e-3 of F0, inequalities violated by up to 4.1e-4), where the interior point's 12
iterations leave 6.9e-5 (``experiments/wbc_admm_accuracy.py``; BENCHMARKS.md). The loop
also reads a smaller matrix: 72 rows squared instead of 90.

Why beside the interior point. On an H100 the whole-body QP is three quarters of a
closed-loop period and a batched Cholesky per interior-point iteration is its cost
(BENCHMARKS.md, profile of 2026-12-16: 42.4 ms per batched call at batch 8192; 50 ADMM
iterations 17.9 ms). ADMM converges slowly from a cold start, but the closed loop's QPs
change little between 2 ms steps: it is started from the previous step's constraint values
and multipliers (``warm``). ``WBCConfig(solver="admm")``; not the default. On an H100
(2026-12-21, batch 8192) the QP takes 10.5 ms per batched call, 3.6 ms of it the 40
iterations, and the closed loop runs at 0.30 of plain MJX's steps per second (BENCHMARKS.md).

Pure JAX, fixed iteration count and static shapes: ``jit``- and ``vmap``-able. On the CPU,
batched Cholesky is the deadlock of :mod:`jaxdmpc.batching`, as for the other solvers
(``jaxdmpc.batching``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import ipqp
from .linalg import by_factor, check_factor, cholesky_factor_inverse, spd_inverse, true_float32

EQ_SCALE = 1e3  # rho on equality rows relative to inequality rows (OSQP's choice)
INFEASIBLE_EPS = 1e-4  # primal_infeasible's relative tolerance (OSQP's eps_pinf default)


class ADMMResult(NamedTuple):
    """x: (n,) primal solution; z: constraint values C x projected on [l, u], one per row of
    C in C's order (:func:`solve_eq_box`, :func:`solve_qp`: (p,), the reduced problem's,
    C x - C x_p; :func:`solve_stacked`: (m + p,), equalities first); y: the multipliers,
    alike; r_prim: () max |C x - z| (reduced: max |C x - C x_p - z|), or the bounds' own
    violation by C x where larger (contradictory bounds lo > hi: z is clipped to hi, so
    |C x - z| alone read 1e-13 on a QP without solution, its lo broken by 1.0); r_dual: ()
    max |Q x + c + C^T y| (:func:`solve_eq_box`: its projection on the null space of A);
    infeasible: () bool, :func:`primal_infeasible`'s certificate from the last iteration
    (the constraints have no common point; r_prim then stays large however many
    iterations). ``(z, y)`` is the warm start of the next solve."""

    x: jnp.ndarray
    z: jnp.ndarray
    y: jnp.ndarray
    r_prim: jnp.ndarray
    r_dual: jnp.ndarray
    infeasible: jnp.ndarray


def cold_start(m: int, p: int = 0, dtype=jnp.float32):
    """The ``warm`` argument equivalent to no warm start: zero constraint values and
    multipliers, shape (m + p,) each (the two counts are summed, so ``cold_start(rows)``
    serves every form): one entry per row of C (:func:`solve_box`,
    :func:`solve_eq_box`), of G (:func:`solve_qp`: p), or of [A; G] (:func:`solve_stacked`:
    m + p)."""
    return jnp.zeros((m + p,), dtype), jnp.zeros((m + p,), dtype)


def _setup_cholesky(K, C, c):
    # K = L Lᵀ; with Li = L^-1 (one triangular solve of n columns) the rest are products:
    # M = C K^-1 Cᵀ = (Li Cᵀ)ᵀ (Li Cᵀ), P = K^-1 Cᵀ = Liᵀ (Li Cᵀ). Why not cho_solve(K, Cᵀ):
    # two triangular solves of nc columns cost 2.2 ms at batch 8192 on an H100 where one
    # Cholesky is 0.9 ms (BENCHMARKS.md, 2026-12-21); the products are cheap there.
    Li = cholesky_factor_inverse(K)
    Wt = Li @ C.T  # (n, nc)
    return Wt.T @ Wt, Li.T @ Wt, -(Li.T @ (Li @ c))  # M, P = K^-1 Cᵀ, a = K^-1 (-c)


def _setup_inverse(K, C, c):
    # K^-1 itself (linalg.spd_inverse: the Pallas kernel under vmap on CUDA), then products.
    # No Tikhonov term: K is the x-step's matrix, so a term would move the fixed point (by
    # 3.3e-7 of the solution in float64 with linalg.JITTER's, tests/test_admmqp.py), where the
    # Cholesky path inverts K as it is; K = Q + Cᵀ R C is positive definite since Q is. With
    # jitter 0 the mean diagonal scales nothing: zero (no reduction over C for it on a GPU)
    X = spd_inverse(K, 0.0, jnp.zeros((), K.dtype))
    P = X @ C.T
    return C @ P, P, -(X @ c)


@true_float32
def solve_box(Q, c, C, lo, hi, iters: int = 50, rho: float = 0.1, alpha: float = 1.6,
              warm=None, factor: str = "auto") -> ADMMResult:  # fmt: skip
    """``iters`` ADMM iterations on ``min ½xᵀQx + cᵀx  s.t.  lo <= Cx <= hi`` (OSQP's form:
    rows with ``lo == hi`` are equalities, ``±inf`` bounds are absent); ``warm = (z, y)``
    from a previous solve of the same shapes, default zeros. ``factor`` (one of
    :data:`jaxdmpc.linalg.FACTORS`): how the setup's ``K^-1`` is had, the inverse of the
    Cholesky factor (``"cholesky"``, as before 2026-12-25) or ``K^-1`` itself (``"inverse"``);
    ``"auto"``: the inverse on CUDA, the factor elsewhere."""
    check_factor("factor", factor)
    dtype = Q.dtype
    nc = C.shape[0]
    r = jnp.where(lo == hi, EQ_SCALE * rho, rho).astype(dtype)
    K = 0.5 * (Q + Q.T) + C.T @ (r[:, None] * C)
    M, P, a = by_factor(factor, _setup_cholesky, _setup_inverse, K, C, c)
    ca = C @ a
    z, y = cold_start(nc, dtype=dtype) if warm is None else warm

    def body(_, st):  # y_prev: the multipliers before the step, for primal_infeasible
        z, y, wbar, _ = st
        w = r * z - y
        zt = ca + M @ w  # C x~ with x~ = K^-1 (-c + C^T w)
        zr = alpha * zt + (1 - alpha) * z
        zn = jnp.clip(zr + y / r, lo, hi)
        return zn, y + r * (zr - zn), alpha * w + (1 - alpha) * wbar, y

    z, y, wbar, y_prev = jax.lax.fori_loop(0, iters, body, (z, y, r * z - y, y))
    x = a + P @ wbar
    Cx = C @ x
    # no larger than |Cx - z| where lo <= hi (z lies in the box): the same residual there
    broken = jnp.maximum(jnp.maximum(lo - Cx, Cx - hi), 0.0)
    r_prim = jnp.maximum(jnp.max(jnp.abs(Cx - z)), jnp.max(broken))
    r_dual = jnp.max(jnp.abs(Q @ x + c + C.T @ y))
    return ADMMResult(x, z, y, r_prim, r_dual, primal_infeasible(C, lo, hi, y - y_prev))


def primal_infeasible(C, lo, hi, dy, eps: float = INFEASIBLE_EPS) -> jnp.ndarray:
    """OSQP's certificate that ``lo <= Cx <= hi`` has no solution (Stellato et al. 2020,
    section 3.4), from the last iteration's change of the multipliers ``dy``: where the set
    is empty, dy converges to a direction with ``C^T dy = 0`` and ``hi^T max(dy, 0) +
    lo^T min(dy, 0) < 0`` (a combination of rows whose bounds contradict each other); where
    it is not empty, dy goes to 0. The direction takes iterations to settle: on random QPs
    of 20 variables and 30 rows made infeasible by two contradicting rows, 40 cold
    iterations certified none of 8, 2000 all 8, float32 as float64 (tests/test_admmqp.py);
    the closed loop's warm starts carry the iterations on from step to step. Both tests are
    relative to ``|dy|_inf``, the first also to the rows' size ``|C|_inf`` (OSQP scales C
    first; this solver does not). As OSQP does, dy's entries that push an absent bound
    (``±inf``: a row's multiplier is >= 0 on its upper bound, <= 0 on its lower) are set to
    0 first: they are rounding, and would make the sum +inf. Returns () bool."""
    dy = jnp.where(jnp.isinf(hi) & (dy > 0), 0.0, dy)
    dy = jnp.where(jnp.isinf(lo) & (dy < 0), 0.0, dy)
    n_dy = jnp.max(jnp.abs(dy))
    c_norm = jnp.max(jnp.sum(jnp.abs(C), 1))
    up = jnp.where(dy > 0, jnp.where(dy > 0, hi, 0.0) * dy, 0.0)
    down = jnp.where(dy < 0, jnp.where(dy < 0, lo, 0.0) * dy, 0.0)
    support = jnp.sum(up + down)
    flat = jnp.max(jnp.abs(C.T @ dy)) <= eps * c_norm * n_dy
    # a row whose own bounds contradict (lo > hi) needs no certificate: z is clipped to hi
    # there, and the iterations run as if lo were absent
    return ((n_dy > 0) & flat & (support < -eps * n_dy)) | jnp.any(lo > hi)


@true_float32
def solve_eq_box(Q, c, A, b, C, lo, hi, iters: int = 40, rho: float = 0.03, alpha: float = 1.6,
                 warm=None, qr=None, factor: str = "auto") -> ADMMResult:  # fmt: skip
    """``iters`` ADMM iterations on ``min ½xᵀQx + cᵀx  s.t.  Ax = b, lo <= Cx <= hi`` with
    the equalities eliminated first (the module docstring's null-space form): A (m, n) of
    full row rank, C (p, n), ``lo``/``hi`` (p,) with ``±inf`` for absent bounds.

    ``x = x_p + Z u`` (:func:`jaxdmpc.ipqp.null_space`) and :func:`solve_box` runs on u with
    the rows ``C Z`` and the bounds shifted by ``C x_p``. The result's ``z`` and ``warm``'s
    are that reduced problem's constraint values, ``C Z u = C x - C x_p``; ``y`` the
    multipliers of the rows of C; ``r_dual`` the reduced dual residual
    ``max |Zᵀ(Q x + c + Cᵀ y)|`` (the part the equalities' multipliers do not absorb),
    ``r_prim`` as :func:`solve_box`'s. Why reduced values: between consecutive walking QPs
    (10 ms apart) they moved less than ``C x`` did at 7 of 9 instants (max change 1.4e-2
    against 2.6e-2 in double support), and warm 40 iterations from them reached qdd 6.5e-5
    of quadprog's, from ``C x`` 1.6e-4 (``experiments/wbc_admm_accuracy.py``, 2026-12-17).
    ``qr``: :func:`jaxdmpc.ipqp.null_space`'s; ``factor``: :func:`solve_box`'s."""
    ns = ipqp.null_space(Q, c, A, b, qr=qr)
    shift = C @ ns.xp
    r = solve_box(ns.H, ns.g, C @ ns.Z, lo - shift, hi - shift, iters=iters, rho=rho,
                  alpha=alpha, warm=warm, factor=factor)  # fmt: skip
    return r._replace(x=ns.xp + ns.Z @ r.x)


def solve_qp(Q, c, A, b, G, h, iters: int = 40, rho: float = 0.03, alpha: float = 1.6,
             warm=None, factor: str = "auto") -> ADMMResult:  # fmt: skip
    """``iters`` ADMM iterations on the QP ``Ax = b, Gx <= h`` (:func:`solve_eq_box` with
    ``C = G``, no lower bounds); ``warm = (z, y)`` from a previous solve (of a QP of the
    same shapes), default :func:`cold_start` of G's rows; ``factor``: :func:`solve_box`'s."""
    lo = jnp.full((G.shape[0],), -jnp.inf, Q.dtype)
    return solve_eq_box(Q, c, A, b, G, lo, h, iters=iters, rho=rho, alpha=alpha, warm=warm,
                        factor=factor)  # fmt: skip


def solve_stacked(Q, c, A, b, G, h, iters: int = 50, rho: float = 0.1, alpha: float = 1.6,
                  warm=None, factor: str = "auto") -> ADMMResult:  # fmt: skip
    """The equalities kept as rows: :func:`solve_box` with ``C = [A; G]`` (122 rows on the
    whole-body QP), their step ``EQ_SCALE`` times ``rho`` (OSQP's form; ``solver="admm"``
    before 2026-12-16, when each torque limit became one two-sided row, and before
    2026-12-17, when the equalities moved to the null space; kept for the experiments that
    compare with it). ``warm = (z, y)``, (m + p,) each, equalities first; ``factor``:
    :func:`solve_box`'s."""
    dtype = Q.dtype
    p = G.shape[0]
    C = jnp.concatenate([A, G], 0)
    lo = jnp.concatenate([b, jnp.full((p,), -jnp.inf, dtype)])
    hi = jnp.concatenate([b, h])
    return solve_box(Q, c, C, lo, hi, iters=iters, rho=rho, alpha=alpha, warm=warm,
                     factor=factor)  # fmt: skip
