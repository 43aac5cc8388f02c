r"""Centralized reference solves of problem (11a) (and of the full problem (9)).

No decomposition: one damped projected Newton method on all jerks at once,

  x+ = Pi_g(x - alpha (H + lambda I)^-1 grad f(x)),

with f the objective of (11a) (``cost_11a``) or (9) (``cost_9``), H its exact Hessian
(``jax.hessian``), lambda a Levenberg damping raised until H + lambda I is positive definite
and the step decreases f, alpha from backtracking, and Pi_g the projector of constraint (2).
Every trial point outside the friction cone evaluates to +inf and is rejected, so the barrier
(6) is never crossed. It is slow (a dense Hessian per iteration) and exists so that tests can
show the dual decomposition reaches the same optimum (the paper's claim of strict
equivalence of (12)-(13) with (11a)).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import objectives as obj
from .constraints import project_vertical
from .dual_decomposition import _feasible_phi, first_guess
from .linalg import true_float32
from .problem import DMPCConfig, PreviewProblem


class CentralizedSolution(NamedTuple):
    """Attributes:
    U: shape=(N, 2). V: shape=(N,). W: shape=(n_t, 2) (zeros for (11a)).
    cost: shape=(), objective at the solution. grad_norm: shape=(), projected-gradient norm.
    iterations: shape=(), Newton iterations run.
    """

    U: jnp.ndarray
    V: jnp.ndarray
    W: jnp.ndarray
    cost: jnp.ndarray
    grad_norm: jnp.ndarray
    iterations: jnp.ndarray


def _pack(U, V, W):
    return jnp.concatenate([U.reshape(-1), V, W.reshape(-1)])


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
    U0, V0 = first_guess(cfg, p)
    U0 = U0.at[: cfg.n_s].set(_feasible_phi(cfg, p, U0[: cfg.n_s], V0[: cfg.n_s]))
    W0 = jnp.zeros((nt if problem == "9" else 0, 2), dtype)
    x0 = _pack(U0, V0, W0)
    nu, nv = 2 * N, N

    def unpack(x):
        return x[:nu].reshape(N, 2), x[nu : nu + nv], x[nu + nv :].reshape(-1, 2)

    def f(x):
        U, V, W = unpack(x)
        if problem == "9":
            return obj.cost_9(cfg, p, U, V, W)
        return obj.cost_11a(cfg, p, U, V)

    def proj(x):
        U, V, W = unpack(x)
        return _pack(U, project_vertical(p.z0[2], V, cfg.dt, lb), W)

    def body(carry):
        x, lam, k, _, fx = carry
        g = jax.grad(f)(x)
        H = jax.hessian(f)(x)
        H = 0.5 * (H + H.T)
        n = x.shape[0]
        scale = jnp.maximum(jnp.mean(jnp.abs(jnp.diag(H))), 1e-30)

        def attempt(lam):
            M = H + lam * scale * jnp.eye(n, dtype=dtype)
            L = jnp.linalg.cholesky(M)
            d = -jax.scipy.linalg.cho_solve((L, True), g)
            xt = proj(x + d)
            ft = f(xt)
            ok = jnp.all(jnp.isfinite(L)) & jnp.isfinite(ft) & (ft <= fx)
            return xt, ft, ok

        def cond(c):
            lam, _, _, ok, j = c
            return (~ok) & (j < 40)

        def inner(c):
            lam, _, _, _, j = c
            lam = jnp.maximum(lam * 10.0, 1e-12)
            xt, ft, ok = attempt(lam)
            return lam, xt, ft, ok, j + 1

        xt, ft, ok = attempt(lam)
        lam, xt, ft, ok, _ = jax.lax.while_loop(cond, inner, (lam, xt, ft, ok, 0))
        x_new = jnp.where(ok, xt, x)
        f_new = jnp.where(ok, ft, fx)
        gn = jnp.linalg.norm(proj(x_new - jax.grad(f)(x_new) / scale) - x_new)
        return x_new, lam * 0.1, k + 1, gn, f_new

    def cond(carry):
        x, lam, k, gn, fx = carry
        return (k < max_iter) & (gn > tol)

    carry = (x0, jnp.asarray(1e-8, dtype), jnp.int32(0), jnp.asarray(jnp.inf, dtype), f(x0))
    x, _, k, gn, fx = jax.lax.while_loop(cond, body, carry)
    U, V, W = unpack(x)
    if problem != "9":
        W = jnp.zeros((nt, 2), dtype)
    return CentralizedSolution(U, V, W, fx, gn, k)


solve_jit = jax.jit(solve, static_argnums=(0, 2, 3))
