r"""Centralized reference solves of problem (11a) (and of the full problem (9)).

No decomposition: one damped projected Newton method (Bertsekas 1982) on all jerks at once.
Constraint (2) bounds the previewed z'' from below, a box in *acceleration* coordinates, so
the iterate is y = (U, a = z''_{1..N}, W) (V follows from a by differences) and each
iteration is

  y+ = clip(y + d),   d_F = -(H_FF + lambda I)^-1 g_F,   d_A = -g_A / (1 + lambda),

with f the objective of (11a) (``cost_11a``) or (9) (``cost_9``), g and H its gradient and
exact Hessian in y (``jax.hessian``, scaled by their mean diagonal), A the bound-active
accelerations whose gradient pushes them further out (within eps of the bound, eps the
projected-gradient step relative to max(1, ||y||), capped), F the rest, and lambda a
Levenberg damping raised until the step decreases f. On A the step is a gradient step, so
the projected arc descends and its fixed points are KKT points of (11a) (a Newton step
projected in another metric is neither: it can go uphill at every length). Every trial point
outside the friction cone evaluates to +inf and is rejected, so the barrier (6) is never
crossed. It is slow (a dense Hessian per iteration) and exists so that tests can show the
dual decomposition reaches the same optimum (the paper's claim of strict equivalence of
(12)-(13) with (11a)).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import objectives as obj
from .constraints import project_vertical, vertical_accelerations
from .dual_decomposition import _feasible_phi, first_guess
from .linalg import true_float32
from .preview import jerks_from_accelerations
from .problem import DMPCConfig, PreviewProblem

EPS_ACTIVE = 1e-3  # m/s^2: largest distance to the bound of (2) at which it counts as active


class CentralizedSolution(NamedTuple):
    """Attributes:
    U: shape=(N, 2). V: shape=(N,). W: shape=(n_t, 2) (zeros for (11a)).
    cost: shape=(), objective at the solution. grad_norm: shape=(), projected-gradient step
    (scaled by the Hessian's mean diagonal) in acceleration coordinates, relative to
    max(1, ||y||).
    iterations: shape=(), Newton iterations run. converged: shape=(), grad_norm <= tol.
    """

    U: jnp.ndarray
    V: jnp.ndarray
    W: jnp.ndarray
    cost: jnp.ndarray
    grad_norm: jnp.ndarray
    iterations: jnp.ndarray
    converged: jnp.ndarray


def _pack(U, a, W):
    return jnp.concatenate([U.reshape(-1), a, W.reshape(-1)])


@true_float32
def solve(
    cfg: DMPCConfig,
    p: PreviewProblem,
    problem: str = "11a",
    max_iter: int = 100,
    tol: float = 1e-10,
) -> CentralizedSolution:
    """Centralized solve of ``problem`` "11a" (U, V) or "9" (U, V, W). Jit with cfg static."""
    N, nt = cfg.n_preview, cfg.n_t
    dtype = p.c0.dtype
    lb = -p.weights.gravity + cfg.accel_margin
    za0 = p.z0[2]
    U0, V0 = first_guess(cfg, p)
    U0 = U0.at[: cfg.n_s].set(_feasible_phi(cfg, p, U0[: cfg.n_s], V0[: cfg.n_s]))
    V0 = project_vertical(za0, V0, cfg.dt, lb)
    W0 = jnp.zeros((nt if problem == "9" else 0, 2), dtype)
    y0 = _pack(U0, vertical_accelerations(za0, V0, cfg.dt), W0)
    nu, nv = 2 * N, N
    n = y0.shape[0]
    in_box = jnp.zeros((n,), bool).at[nu : nu + nv].set(True)
    lower = jnp.where(in_box, jnp.asarray(lb, dtype), -jnp.inf)

    def unpack(y):
        a = y[nu : nu + nv]
        return y[:nu].reshape(N, 2), jerks_from_accelerations(za0, a, cfg.dt), y[nu + nv :]

    def f(y):
        U, V, W = unpack(y)
        if problem == "9":
            return obj.cost_9(cfg, p, U, V, W.reshape(-1, 2))
        return obj.cost_11a(cfg, p, U, V)

    def clip(y):
        return jnp.maximum(y, lower)

    def pg_step(y, g, scale):
        # relative to the iterate: float64 rounding floors it near 1e-12 * ||y||
        return jnp.linalg.norm(clip(y - g / scale) - y) / jnp.maximum(jnp.linalg.norm(y), 1.0)

    def body(carry):
        y, lam, k, _, fy, _ = carry
        g = jax.grad(f)(y)
        H = jax.hessian(f)(y)
        H = 0.5 * (H + H.T)
        scale = jnp.maximum(jnp.mean(jnp.abs(jnp.diag(H))), 1e-30)
        eps = jnp.minimum(EPS_ACTIVE, pg_step(y, g, scale))
        active = in_box & (y <= lower + eps) & (g > 0)
        free = ~active
        Hf = jnp.where(free[:, None] & free[None, :], H, 0.0) + jnp.diag(
            jnp.where(active, scale, 0.0)
        )

        def attempt(lam):
            M = Hf + lam * scale * jnp.eye(n, dtype=dtype)
            L = jnp.linalg.cholesky(M)
            d = -jax.scipy.linalg.cho_solve((L, True), g)
            yt = clip(y + d)
            ft = f(yt)
            ok = jnp.all(jnp.isfinite(L)) & jnp.isfinite(ft) & (ft <= fy)
            return yt, ft, ok

        def cond(c):
            lam, _, _, ok, j = c
            return (~ok) & (j < 40)

        def inner(c):
            lam, _, _, _, j = c
            lam = jnp.maximum(lam * 10.0, 1e-12)
            yt, ft, ok = attempt(lam)
            return lam, yt, ft, ok, j + 1

        yt, ft, ok = attempt(lam)
        lam, yt, ft, ok, _ = jax.lax.while_loop(cond, inner, (lam, yt, ft, ok, 0))
        y_new = jnp.where(ok, yt, y)
        f_new = jnp.where(ok, ft, fy)
        gn = pg_step(y_new, jax.grad(f)(y_new), scale)
        return y_new, lam * 0.1, k + 1, gn, f_new, ~ok  # no step decreased f: stuck, stop

    def cond(carry):
        y, lam, k, gn, fy, stuck = carry
        return (k < max_iter) & (gn > tol) & ~stuck

    inf = jnp.asarray(jnp.inf, dtype)
    carry = (y0, jnp.asarray(1e-8, dtype), jnp.int32(0), inf, f(y0), jnp.asarray(False))
    y, _, k, gn, fy, _ = jax.lax.while_loop(cond, body, carry)
    U, V, W = unpack(y)
    W = W.reshape(-1, 2) if problem == "9" else jnp.zeros((nt, 2), dtype)
    return CentralizedSolution(U, V, W, fy, gn, k, gn <= tol)


solve_jit = jax.jit(solve, static_argnums=(0, 2, 3))
