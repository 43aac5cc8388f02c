r"""The paper's postural-stability objectives and regularisers (sections III.A and III.C).

With previewed CoM horizontal state (c, c', c''), height state (z, z', z'') and torso
accelerations a'' at step i (section III.B), mass M, upper-body inertia (I_x, I_y), gravity g:

* eq. (5), balance without rotation:
  h^b = || (g + z'') (p^r - c) + z c'' ||^2.
* eq. (4), tip-over with torso rotation. From the momentum equation (3) about the CoP with
  Hdot_G = (I_x a''_x, I_y a''_y) and right-handed angles (a_x about x, a_y about y):
  x-row: (g + z'') (p^r_x - c_x) + z c''_x + a''_y I_y / M,
  y-row: (g + z'') (p^r_y - c_y) + z c''_y - a''_x I_x / M.
  The paper prints "- a''_y I_y / M" in the x-row, which is the same equation with the pitch
  angle measured about -y; we keep the right-handed convention of MuJoCo so that the torso
  rotates the way the simulated robot does.
* eq. (1), (6), slippage: F_n = M (z'' + g), F_t = M ||c''||, and for F_t < mu F_n
  h^s = -log(mu^2 F_n^2 - F_t^2) + log(mu^2 F_n^2) = -log(1 - ||c''||^2 / (mu^2 (g + z'')^2)).
  It is a barrier: :func:`h_slippage` returns +inf outside its domain (and a zero gradient
  there, never NaN); :func:`cone_step_limit` gives the largest step that stays inside, so that
  the solver never evaluates it outside.
* Regularisers (section III.C): H^u = omega_u sum_{i=0}^{n-1} ||u_i||^2,
  H^v = omega_v sum v_i^2, H^z = sum_{i=1}^n ||Omega_z (z_i - z^r_i)||^2 on the height state,
  H^w = sum_{i=1}^n ||Omega_w (a_i - a^r_i)||^2 on the torso state, per axis.
* Regularised costs (9). The printed line defining G^b and G^s is garbled by extraction; we
  implement the reading consistent with (11a)-(13):
  G^b_{n_b} = omega_b sum h^b + H^u_{n_b} + H^z_{n_b},
  G^s_{n_s} = omega_s sum h^s + H^v_{n_s},
  G^t_{n_t} = omega_t sum h^t + H^w_{n_t}.

Every function is written for one instance; batch with ``jax.vmap``.
"""

from __future__ import annotations

import jax.numpy as jnp

from .preview import Trajectory, preview, preview_many
from .problem import DMPCConfig, PreviewProblem, Weights


def zmp_residual(c: Trajectory, z: Trajectory, zmp_ref: jnp.ndarray, g) -> jnp.ndarray:
    """(g + z'') (p^r - c) + z c'', shape=(n, 2): the vector inside eq. (5)."""
    return (g + z.acc)[:, None] * (zmp_ref - c.pos) + z.pos[:, None] * c.acc


def h_balance(c: Trajectory, z: Trajectory, zmp_ref: jnp.ndarray, g) -> jnp.ndarray:
    """Eq. (5) at every previewed step, shape=(n,)."""
    return jnp.sum(zmp_residual(c, z, zmp_ref, g) ** 2, axis=-1)


def tipover_residual(
    c: Trajectory, z: Trajectory, a_acc: jnp.ndarray, zmp_ref: jnp.ndarray, w: Weights
) -> jnp.ndarray:
    """The vector inside eq. (4), shape=(n, 2) (see the module docstring for the signs)."""
    rot = jnp.stack([a_acc[:, 1] * w.inertia[1], -a_acc[:, 0] * w.inertia[0]], axis=-1) / w.mass
    return zmp_residual(c, z, zmp_ref, w.gravity) + rot


def h_tipover(c, z, a_acc, zmp_ref, w: Weights) -> jnp.ndarray:
    """Eq. (4) at every previewed step, shape=(n,)."""
    return jnp.sum(tipover_residual(c, z, a_acc, zmp_ref, w) ** 2, axis=-1)


def friction_ratio_sq(c_acc: jnp.ndarray, z_acc: jnp.ndarray, mu, g) -> jnp.ndarray:
    """F_t^2 / (mu F_n)^2 from eq. (1), shape=(n,); >= 1 means outside the friction cone."""
    s = g + z_acc
    return jnp.sum(c_acc**2, axis=-1) / (mu * mu * s * s)


def in_cone(c_acc, z_acc, mu, g) -> jnp.ndarray:
    """True where F_t < mu F_n and F_n > 0 (the domain of eq. (6)), shape=(n,)."""
    s = g + z_acc
    return (s > 0) & (jnp.sum(c_acc**2, axis=-1) < (mu * s) ** 2)


def h_slippage(c_acc: jnp.ndarray, z_acc: jnp.ndarray, mu, g) -> jnp.ndarray:
    """Eq. (6), shape=(n,): +inf (zero gradient) outside the cone, never NaN."""
    inside = in_cone(c_acc, z_acc, mu, g)
    s = jnp.where(inside, g + z_acc, 1.0)
    ca = jnp.where(inside[:, None], c_acc, 0.0)
    r = jnp.sum(ca**2, axis=-1) / (mu * mu * s * s)
    return jnp.where(inside, -jnp.log1p(-r), jnp.inf)


def cone_exit(A, B, C) -> jnp.ndarray:
    """Smallest alpha > 0 with ``A alpha^2 + 2 B alpha + C = 0``, elementwise; +inf where none.

    The crossing of a ray with the friction cone: C <= 0 (the start inside; a rounding
    above 0 is taken as 0, on the surface). Each case in the form without cancellation:
    B > 0 (the ray moves outward) -C / (B + sqrt(B^2 - A C)); B <= 0 (it moves inward first,
    and leaves through the far side only if A > 0) (sqrt(B^2 - A C) - B) / A. The single
    form -C / (B + sqrt(...)) of both loses every digit for B < 0 in float32 near the
    surface (its denominator a difference of near-equal numbers): +inf, "never leaves", for
    rays that do (tests/test_objectives.py).
    """
    C = jnp.minimum(C, 0.0)
    disc = B * B - A * C
    root = jnp.sqrt(jnp.maximum(disc, 0.0))
    outward = B > 0
    leaves = jnp.where(outward, disc >= 0, A > 0)
    den = jnp.where(outward, B + root, jnp.where(A > 0, A, 1.0))
    num = jnp.where(outward, -C, root - B)
    return jnp.where(leaves, num / jnp.where(leaves, den, 1.0), jnp.inf)


def cone_step_limit(c_acc, dc_acc, z_acc, dz_acc, mu, g) -> jnp.ndarray:
    """Largest alpha >= 0 with (c'' + alpha dc'', z'' + alpha dz'') inside the cone, shape=().

    Solves ||a + alpha b||^2 = mu^2 (s + alpha e)^2 at each step (s = g + z'') for its
    smallest positive root (:func:`cone_exit`). Returns +inf when the whole ray stays
    inside. Assumes the start point is inside.
    """
    s = g + z_acc
    m2 = mu * mu
    A = jnp.sum(dc_acc**2, -1) - m2 * dz_acc**2
    B = jnp.sum(c_acc * dc_acc, -1) - m2 * s * dz_acc
    C = jnp.sum(c_acc**2, -1) - m2 * s * s
    return jnp.min(cone_exit(A, B, C))


def H_u(U: jnp.ndarray, w: Weights) -> jnp.ndarray:
    """H^u over the length of U: omega_u sum ||u_i||^2."""
    return w.omega_u * jnp.sum(U**2)


def H_v(V: jnp.ndarray, w: Weights) -> jnp.ndarray:
    """H^v over the length of V: omega_v sum v_i^2."""
    return w.omega_v * jnp.sum(V**2)


def _state(t: Trajectory) -> jnp.ndarray:
    return jnp.stack([t.pos, t.vel, t.acc], axis=1)  # (n, 3, *axes)


def H_z(z: Trajectory, z_ref: jnp.ndarray, w: Weights) -> jnp.ndarray:
    """H^z: sum_i ||Omega_z (z_i - z^r_i)||^2 with z_ref shape=(n, 3)."""
    return jnp.sum((w.Omega_z[None] * (_state(z) - z_ref)) ** 2)


def H_w(a: Trajectory, a_ref: jnp.ndarray, w: Weights) -> jnp.ndarray:
    """H^w: sum_i ||Omega_w (a_i - a^r_i)||^2 per axis, a_ref shape=(n, 3, 2)."""
    return jnp.sum((w.Omega_w[None, :, None] * (_state(a) - a_ref)) ** 2)


def G_balance(cfg: DMPCConfig, p: PreviewProblem, U: jnp.ndarray, V: jnp.ndarray):
    """G^b_{n_b}(U, V) of (9), with U shape=(n_b, 2), V shape=(n_b,)."""
    n = U.shape[0]
    w = p.weights
    c, z = preview_many(((p.c0, U), (p.z0, V)), cfg.dt, cfg.preview_method)
    hb = jnp.sum(h_balance(c, z, p.zmp_ref[:n], w.gravity))
    return w.omega_b * hb + H_u(U, w) + H_z(z, p.z_ref[:n], w)


def _ray_previews(cfg: DMPCConfig, p: PreviewProblem, U, V, dU, dV):
    """Previews of (U, V) from the measured state and of (dU, dV) from rest: along the ray
    (U + a dU, V + a dV) every previewed quantity is the first plus a times the second."""
    zero_c, zero_z = jnp.zeros_like(p.c0), jnp.zeros_like(p.z0)
    pairs = ((p.c0, U), (p.z0, V), (zero_c, dU), (zero_z, dV))
    return preview_many(pairs, cfg.dt, cfg.preview_method)


def G_balance_ray(cfg: DMPCConfig, p: PreviewProblem, U, V, dU, dV, alphas) -> jnp.ndarray:
    """G^b(U + a dU, V + a dV) - G^b(U, V) for each a of ``alphas`` (shape=(k,)), in closed form.

    Along the ray the previews are affine in a, so the residual of (5) is a quadratic
    r0 + a r1 + a^2 r2 and G^b a quartic in a; its four coefficients come from one preview of
    (U, V) and one of (dU, dV), and the difference is formed from them, not by cancelling two
    evaluations of G^b. Every trial of a backtracking line search then costs a few flops.
    """
    n, w = U.shape[0], p.weights
    c, z, dc, dz = _ray_previews(cfg, p, U, V, dU, dV)
    s, ds = (w.gravity + z.acc)[:, None], dz.acc[:, None]
    e = p.zmp_ref[:n] - c.pos
    r0 = s * e + z.pos[:, None] * c.acc
    r1 = ds * e - s * dc.pos + dz.pos[:, None] * c.acc + z.pos[:, None] * dc.acc
    r2 = dz.pos[:, None] * dc.acc - ds * dc.pos
    ez = w.Omega_z[None] * (_state(z) - p.z_ref[:n])
    dez = w.Omega_z[None] * _state(dz)
    a1 = 2 * (w.omega_b * jnp.sum(r0 * r1) + w.omega_u * jnp.sum(U * dU) + jnp.sum(ez * dez))
    a2 = w.omega_b * jnp.sum(r1 * r1 + 2 * r0 * r2) + w.omega_u * jnp.sum(dU * dU)
    a2 = a2 + jnp.sum(dez * dez)
    a3 = 2 * w.omega_b * jnp.sum(r1 * r2)
    a4 = w.omega_b * jnp.sum(r2 * r2)
    a = jnp.asarray(alphas, U.dtype)
    return a * (a1 + a * (a2 + a * (a3 + a * a4)))


def G_slippage_ray(cfg: DMPCConfig, p: PreviewProblem, U, V, dU, dV, alphas) -> jnp.ndarray:
    """G^s(U + a dU, V + a dV) - G^s(U, V) for each a of ``alphas`` (shape=(k,)); +inf where
    the trial leaves the friction cone. Assumes (U, V) inside.

    Along the ray the accelerations are affine, c'' + a dc'' and s + a ds (s = g + z''). With
    q = ||c''||^2, h^s = -log(1 - r), r = q / (mu s)^2, each step's change is
    -log1p((r - r_a) / (1 - r)), and r - r_a = (q (2 a s ds + a^2 ds^2) - (2 a c''.dc'' +
    a^2 ||dc''||^2) s^2) / (mu^2 s^2 s_a^2) carries no q s^2 - q s^2 cancellation: the
    difference is resolved where two evaluations of G^s would round to the same float.
    """
    w = p.weights
    c, z, dc, dz = _ray_previews(cfg, p, U, V, dU, dV)
    a = jnp.asarray(alphas, U.dtype)[:, None]
    s, ds = (w.gravity + z.acc)[None], dz.acc[None]
    q = jnp.sum(c.acc**2, axis=-1)[None]
    q1, q2 = 2 * jnp.sum(c.acc * dc.acc, axis=-1)[None], jnp.sum(dc.acc**2, axis=-1)[None]
    s_a = s + a * ds
    q_a = q + a * (q1 + a * q2)
    m2 = w.mu * w.mu
    inside = (s_a > 0) & (q_a < m2 * s_a * s_a)
    num = q * a * (2 * s * ds + a * ds * ds) - a * (q1 + a * q2) * s * s
    one_m = 1.0 - q / (m2 * s * s)
    den = jnp.where(inside, m2 * s * s * s_a * s_a * one_m, 1.0)
    dh = -jnp.log1p(jnp.where(inside, num / den, 0.0))
    dh = jnp.where(jnp.all(inside, axis=-1), jnp.sum(dh, axis=-1), jnp.inf)
    dH = w.omega_v * a[:, 0] * (2 * jnp.sum(V * dV) + a[:, 0] * jnp.sum(dV * dV))
    return w.omega_s * dh + dH


def G_slippage(cfg: DMPCConfig, p: PreviewProblem, U: jnp.ndarray, V: jnp.ndarray):
    """G^s_{n_s}(U, V) of (9), with U shape=(n_s, 2), V shape=(n_s,); +inf outside the cone."""
    w = p.weights
    c, z = preview_many(((p.c0, U), (p.z0, V)), cfg.dt, cfg.preview_method)
    hs = jnp.sum(h_slippage(c.acc, z.acc, w.mu, w.gravity))
    return w.omega_s * hs + H_v(V, w)


def G_tipover(cfg: DMPCConfig, p: PreviewProblem, U, V, W):
    """G^t_{n_t}(U, V, W) of (9), with U, W shape=(n_t, 2), V shape=(n_t,)."""
    n = W.shape[0]
    w = p.weights
    c, z, a = preview_many(((p.c0, U), (p.z0, V), (p.a0, W)), cfg.dt, cfg.preview_method)
    ht = jnp.sum(h_tipover(c, z, a.acc, p.zmp_ref[:n], w))
    return w.omega_t * ht + H_w(a, p.a_ref[:n], w)


def cost_11a(cfg: DMPCConfig, p: PreviewProblem, U: jnp.ndarray, V: jnp.ndarray):
    """Objective of (11a): G^b(U^{n_b}, V^{n_b}) + G^s(U^{n_s}, V^{n_s}); U (N, 2), V (N,)."""
    nb, ns = cfg.n_b, cfg.n_s
    return G_balance(cfg, p, U[:nb], V[:nb]) + G_slippage(cfg, p, U[:ns], V[:ns])


def cost_9(cfg: DMPCConfig, p: PreviewProblem, U, V, W):
    """Objective of problem (9): (11a) plus G^t(U^{n_t}, V^{n_t}, W)."""
    nt = cfg.n_t
    return cost_11a(cfg, p, U, V) + G_tipover(cfg, p, U[:nt], V[:nt], W)


def vertical_feasible(cfg: DMPCConfig, p: PreviewProblem, V: jnp.ndarray) -> jnp.ndarray:
    """Constraint (2) on every previewed step: z''_i >= -g + accel_margin, shape=()."""
    z = preview(p.z0, V, cfg.dt, cfg.preview_method)
    lb = -p.weights.gravity + cfg.accel_margin
    return jnp.all(z.acc >= lb - 1e-6 * (1.0 + jnp.abs(lb)))
