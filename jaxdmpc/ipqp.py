r"""Null-space interior-point QP solver: the whole-body QP's second solver beside qpax.

Solves

.. math::

    \min_x \tfrac12 x^\top Q x + c^\top x \quad\text{s.t.}\quad Ax = b,\; Gx \le h

(qpax's form, :class:`jaxdmpc.wbc.QP`), with :math:`A \in \mathbb R^{m\times n}` of full row
rank and :math:`Q` positive definite on the null space of :math:`A`.

Method. The equalities are eliminated once per QP: a QR factorisation (Householder
reflections in plain XLA, :func:`jaxdmpc.linalg.householder_qr`)
:math:`A^\top = [Y\; Z]\,[R_1; 0]` gives a particular solution
:math:`x_p = Y R_1^{-\top} b` and a basis :math:`Z` of the null space, so that
:math:`x = x_p + Zu` and the QP becomes the inequality-only one

.. math::

    \min_u \tfrac12 u^\top (Z^\top Q Z) u + (Z^\top(Qx_p + c))^\top u
    \quad\text{s.t.}\quad GZu \le h - Gx_p

in :math:`n - m` variables. A Mehrotra predictor-corrector interior point (slacks
:math:`s`, multipliers :math:`z`, CVXOPT's starting point) runs a fixed number of iterations
on it: one Cholesky factorisation of :math:`n - m` rows an iteration, shared by the
predictor and the corrector, where qpax's KKT solve factorises twice (of :math:`n` and
:math:`m` rows) plus an :math:`m`-column triangular solve. As in qpax, :math:`s` and
:math:`z` are floored at :math:`\sqrt{\varepsilon_{32}}` at the start of each iteration, so
that the float32 Cholesky stays well conditioned (without it the iterate stalled 1e-2 away
from quadprog's solution on two double-support QPs). The equality multipliers :math:`y`
come from the stationarity rows at the end, through :math:`R_1`.

The Newton matrix's factor (``factor``, ``wbc.factor``, one of
:data:`jaxdmpc.linalg.FACTORS`): LAPACK's Cholesky and two triangular solves a right-hand
side (``"cholesky"``), or its explicit inverse and a product (``"inverse"``: under ``vmap``
on CUDA the Pallas kernel of :mod:`jaxdmpc.gpu_inverse`, one program a 56-row matrix,
where the Cholesky path is cuSOLVER's batched factorisation and four batched triangular
solves an iteration, five custom calls in the compile-only H100 listing against the
kernel's one, ``experiments/results/aot_kernels_h100_wbc.json``). The Newton matrix goes to
:func:`jaxdmpc.linalg.spd_factor` as its parts ``Hr`` and ``(Gr, w)``: on a GPU formed
inside the kernel (the default since 2026-12-25; on an H200 at batch 8192 the QP 19.33 ->
17.94 ms), or by XLA before it with ``JAXDMPC_GRAM_IN_KERNEL=0``. ``"auto"``, the default,
is the inverse on CUDA and Cholesky elsewhere, so the CPU's iterates are those of before
2026-12-25 to the bit. The inverse reaches the Cholesky path's accuracy: on the 9 walking
QPs of ``experiments/wbc_admm_accuracy.py`` joint accelerations 7.0e-5 of quadprog's both
ways (the kernel's own code, interpreted on the CPU, alike; not yet checked on a GPU;
BENCHMARKS.md); the Tikhonov term of :func:`jaxdmpc.linalg.spd_inverse` changes the step,
not the fixed point (the residuals are formed from the QP itself).

Why beside qpax. The whole-body QP's equalities (the floating-base dynamics and the stance
soles, :mod:`jaxdmpc.wbc`) do not change during the iterations, yet qpax's KKT solve
treats them afresh in every iteration; here they cost one QR per QP. Measured on the 2-core
CPU on a rollout QP (74 variables): 1.07 ms against qpax's 2.36 ms for 12 iterations, at the
same accuracy against quadprog (float64 active set): over 210 walking QPs, joint-acceleration
error median 4.3e-5, max 2.6e-4 (qpax: 2e-5, 3e-4); on the closed loop 1.79x qpax's steps
per second (BENCHMARKS.md). ``WBCConfig(solver="nullspace")``, the default; qpax stays
selectable and is the tests' second reference.

The residuals (``residuals``, :data:`RESIDUALS`). ``"tracked"`` (the default since
2026-12-25) carries the primal residual's ``t = Gr u - hr`` through the iterations as
``t + a Gr du``, the product the step needs anyway, and folds the dual residual's
``Grᵀ z`` into the Newton right-hand side (predictor ``-(Hr u + gr) - Grᵀ(W rp)``, corrector
the same with ``W rp - delta / s``): the same Newton steps in exact arithmetic, one
product over ``Gr`` fewer an iteration in the compile-only H100 listing (XLA had already
fused ``Grᵀ z`` with the predictor's product: 273.6 -> 252.8 KB a QP, 186.5 KB with
``JAXDMPC_GRAM_IN_KERNEL=1``; ``experiments/aot_kernels.py --what wbc --every-kernel``).
``"formed"`` forms both from the QP each iteration, as before: the reference. On the 9
walking QPs of ``experiments/wbc_admm_accuracy.py`` both give joint accelerations 6.9e-5 of
quadprog's (``experiments/results/wbc_accuracy_ip_residuals.json``); on an H200 at batch
8192 the QP 1.04x faster tracked (1.09x with the Gram term in the kernel, BENCHMARKS.md).

Pure JAX, fixed iteration count and static shapes: ``jit``- and ``vmap``-able. On the CPU,
batched Cholesky is the deadlock of :mod:`jaxdmpc.batching`, as for qpax.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from .errors import ConfigError
from .linalg import check_factor, householder_qr, spd_factor, spd_factor_solve, true_float32

FLOOR = 3.5e-4  # sqrt(float32 eps): slacks and duals floored at each iteration
# solve_qp's primal residual Gr u + s - hr: "tracked" carries t = Gr u - hr through the
# iterations (t + a Gr du, the product the step already needs); "formed" recomputes it and
# the dual residual's Gr^T z from the QP each iteration (before 2026-12-25, the reference)
RESIDUALS = ("tracked", "formed")


class IPResult(NamedTuple):
    """x: (n,) primal solution; s: (p,) inequality slacks (h - Gx); z: (p,) inequality
    multipliers; y: (m,) equality multipliers; iterations: () int32, the iterations run."""

    x: jnp.ndarray
    s: jnp.ndarray
    z: jnp.ndarray
    y: jnp.ndarray
    iterations: jnp.ndarray


def _step_to_boundary(v, dv):
    return jnp.minimum(1.0, jnp.min(jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), 1.0)))


class NullSpace(NamedTuple):
    """The equalities ``Ax = b`` eliminated (:func:`null_space`): ``x = xp + Z u`` for every
    ``u``, with ``A^T = [Y Z] [R1; 0]`` (a complete QR); ``H = ZᵀQZ`` and ``g = Zᵀ(Q xp + c)``
    the reduced Hessian and gradient; ``Q`` the symmetrised Hessian they came from."""

    xp: jnp.ndarray
    Y: jnp.ndarray
    Z: jnp.ndarray
    R1: jnp.ndarray
    H: jnp.ndarray
    g: jnp.ndarray
    Q: jnp.ndarray


def lapack_qr(M):
    """``jnp.linalg.qr(M, mode="complete")``: LAPACK's geqrf and orgqr on the CPU, cuSOLVER's on
    a GPU (:func:`null_space`'s ``qr`` before 2026-12-21, now its reference)."""
    return jnp.linalg.qr(M, mode="complete")


@true_float32
def null_space(Q, c, A, b, qr=None) -> NullSpace:
    """Eliminate ``Ax = b`` (A (m, n) of full row rank) from ``min ½xᵀQx + cᵀx``: the
    quadratic in u of ``x = xp + Z u`` (the module docstring's first step; shared by this
    solver and the null-space ADMM, :func:`jaxdmpc.admmqp.solve_eq_box`). ``qr``: the
    complete QR of ``Aᵀ``, a function of it returning (Q (n, n), R (n, m)); default
    :func:`jaxdmpc.linalg.householder_qr` (:func:`lapack_qr` is the reference)."""
    m = A.shape[0]
    Qf, R = (qr or householder_qr)(A.T)
    Y, Z, R1 = Qf[:, :m], Qf[:, m:], R[:m]
    xp = Y @ jsl.solve_triangular(R1.T, b, lower=True)
    Q = 0.5 * (Q + Q.T)
    return NullSpace(xp=xp, Y=Y, Z=Z, R1=R1, H=Z.T @ Q @ Z, g=Z.T @ (Q @ xp + c), Q=Q)


@true_float32
def equality_multipliers(ns: NullSpace, c, x, Ct_y):
    """The multipliers of ``Ax = b`` at ``x`` from the stationarity rows
    ``Q x + c + Aᵀ y_eq + Ct_y = 0`` projected on range(Aᵀ) (``Ct_y``: the other
    constraints' transposed rows times their multipliers)."""
    return -jsl.solve_triangular(ns.R1, ns.Y.T @ (ns.Q @ x + c + Ct_y))


@true_float32
def solve_qp(
    Q, c, A, b, G, h, iters: int = 12, factor: str = "auto", residuals: str = "tracked"
) -> IPResult:
    """``min ½xᵀQx + cᵀx  s.t.  Ax = b, Gx <= h`` after ``iters`` iterations (see the module
    docstring): Q (n, n), c (n,), A (m, n) of full row rank, b (m,), G (p, n), h (p,).
    ``factor``: how each iteration's Newton matrix is factored, one of
    :data:`jaxdmpc.linalg.FACTORS` (``"auto"``: its explicit inverse on CUDA, by the Pallas
    kernel under ``vmap``; LAPACK's Cholesky elsewhere, as before 2026-12-25).

    No convergence test (the iterations are fixed): judge the result by its KKT residual
    (:func:`jaxdmpc.wbc.kkt_residual`).
    """
    check_factor("factor", factor)
    if residuals not in RESIDUALS:
        raise ConfigError("residuals", residuals, "one of " + ", ".join(map(repr, RESIDUALS)))
    ns = null_space(Q, c, A, b)
    xp, Z, Hr, gr = ns.xp, ns.Z, ns.H, ns.g
    Gr = G @ Z
    hr = h - G @ xp
    # the Newton matrices' mean diagonals, (tr Hr + sum_i w_i |Gr_i|^2) / n for weights w,
    # from two reductions done once: no pass over each matrix for its trace on a GPU
    n_u = Hr.shape[0]
    tr_h, row_sq = jnp.trace(Hr), jnp.sum(Gr * Gr, axis=1)

    def solver(w):  # the Newton matrix Hr + Grᵀ diag(w) Gr, formed where it is factored
        F = spd_factor(Hr, factor, (tr_h + w @ row_sq) / n_u, gram=(Gr, w))
        return lambda r: spd_factor_solve(F, r, factor)

    u = solver(jnp.ones_like(hr))(-gr + Gr.T @ hr)
    r0 = Gr @ u - hr
    s = jnp.where(jnp.max(r0) < 0, -r0, -r0 + 1.0 + jnp.max(r0))  # CVXOPT's start
    z = jnp.where(jnp.min(r0) <= 0, r0 + 1.0 - jnp.min(r0), r0)
    p = s.shape[0]

    def formed(_, st):  # the residuals formed from the QP each iteration (the reference)
        u, s, z, t = st
        s, z = jnp.maximum(s, FLOOR), jnp.maximum(z, FLOOR)  # as qpax: f32 Cholesky stays sane
        rd = Hr @ u + gr + Gr.T @ z
        rp = Gr @ u + s - hr
        W = z / s
        solve = solver(W)

        def newton(rc):
            du = solve(-rd - Gr.T @ ((z * rp - rc) / s))
            ds = -rp - Gr @ du
            return du, ds, (-rc - z * ds) / s

        _, ds_a, dz_a = newton(s * z)
        a = jnp.minimum(_step_to_boundary(s, ds_a), _step_to_boundary(z, dz_a))
        mu = jnp.dot(s, z) / p
        sigma = (jnp.dot(s + a * ds_a, z + a * dz_a) / jnp.dot(s, z)) ** 3
        du, ds, dz = newton(s * z + ds_a * dz_a - sigma * mu)
        a = 0.99 * jnp.minimum(_step_to_boundary(s, ds), _step_to_boundary(z, dz))
        return u + a * du, s + a * ds, z + a * dz, t

    def tracked(_, st):  # t = Gr u - hr carried; the same Newton step, two Gr products fewer
        u, s, z, t = st
        s, z = jnp.maximum(s, FLOOR), jnp.maximum(z, FLOOR)
        q = Hr @ u + gr
        rp = t + s
        W = z / s
        solve = solver(W)

        def newton(v):  # formed's newton(s z + delta) with v = W rp - delta / s
            du = solve(-q - Gr.T @ v)
            g_du = Gr @ du
            return du, g_du, -rp - g_du

        _, _, ds_a = newton(W * rp)
        dz_a = -z - W * ds_a
        a = jnp.minimum(_step_to_boundary(s, ds_a), _step_to_boundary(z, dz_a))
        mu = jnp.dot(s, z) / p
        sigma = (jnp.dot(s + a * ds_a, z + a * dz_a) / jnp.dot(s, z)) ** 3
        delta = ds_a * dz_a - sigma * mu
        du, g_du, ds = newton(W * rp - delta / s)
        dz = -z - (delta + z * ds) / s
        a = 0.99 * jnp.minimum(_step_to_boundary(s, ds), _step_to_boundary(z, dz))
        return u + a * du, s + a * ds, z + a * dz, t + a * g_du

    body = tracked if residuals == "tracked" else formed
    u, s, z, _ = jax.lax.fori_loop(0, iters, body, (u, s, z, r0))
    x = xp + Z @ u
    y = equality_multipliers(ns, c, x, G.T @ z)
    return IPResult(x=x, s=s, z=z, y=y, iterations=jnp.asarray(iters, jnp.int32))
