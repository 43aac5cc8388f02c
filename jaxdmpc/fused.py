r"""The DMPC's iterations fused into one kernel per solve (Pallas; Triton on a GPU).

Why. A vmapped :func:`jaxdmpc.dual_decomposition.solve` on a GPU is bound by memory traffic:
XLA splits an iteration into about 150 kernels, each writing its intermediate arrays to
memory for the next, about 700 KB per instance and iteration where the instance's own data
(its metrics and iterate) are 40 KB (BENCHMARKS.md, "H100, 2026-12-16"). And a vmapped
``while_loop`` runs every instance until the slowest has converged. Here one program of the
kernel runs one instance's whole solve, metric refreshes and line searches included, with
its vectors and matrices in registers: it reads its problem and first guess once, writes its
final state once, and stops at its own iteration count.

What. The same iterations as :func:`jaxdmpc.dual_decomposition.solve` (Fig. 4, the metrics of
:mod:`jaxdmpc.preconditioning`, the two-metric step on constraint (2), Armijo backtracking,
the friction-cone step limit, the stopping test), for ``scheme="admm"`` (the default) and
``line_search="sequential"``, ``bound_step="two_metric"``, ``preconditioner="gauss_newton"``;
other settings raise :class:`jaxdmpc.errors.ConfigError` naming the field. The first guess
(:func:`dual_decomposition.init_state`) and the end of the solve (the admissible solution,
the torso stage (11b), costs, flags: :func:`dual_decomposition.finish`) are the library's
own, in XLA. The per-iteration log is not recorded (``log`` is None): it is the diagnostic
path's, :func:`dual_decomposition.solve`.

How. Triton needs power-of-two array sizes and has neither slices nor a reverse cumsum (the
transpose of a cumsum), nor ``reduce_and`` or a stack of scalars. So each subproblem lives
in tiles of the next power of two of its horizon (:func:`pad_size`: 64 for n_b = 40, 16 for
n_s = 10; the multipliers in the smaller), zero beyond its length (masks on the loads, stores
and sums); shifts and cumulative sums are products with 0/1 matrices built from ``iota``;
element k of a vector, a column, or the first steps of a longer tile are masked sums; the SPD
inverses are the sweep operator (Goodnight 1979) over the pivots of the real size. The same
single-instance functions run without Pallas (``method="xla"``: padded and vmapped by XLA,
on the CPU in chunks of :data:`jaxdmpc.batching.CPU_CHUNK`, see ``_run_xla``), which is how
the CPU tests compare them with the library's solve quickly; ``method="pallas"`` with
``interpret=True`` runs the kernel itself on the CPU (slowly), and compiles with Triton on
a GPU. A non-finite problem or iterate comes back as the library's solve returns it: the
first guess or zeros, flagged ``nonfinite``.

Backends. jax 0.11 deprecates Pallas' Triton backend (a ``DeprecationWarning`` at lowering)
in favour of Mosaic GPU; on the jax versions this library runs on (0.10.2 in CI, 0.11.2 on the
GPU machine) it lowers for CUDA (checked on both). ``tests/test_fused.py`` lowers it for an
abstract H100 on every run, so a jax that drops it fails a test, not a sweep.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import dual_decomposition as dd
from . import objectives as obj
from . import preconditioning as pc
from .batching import chunked_vmap, default_chunk
from .errors import ConfigError
from .linalg import GUARD_FACTOR, GUARD_RETRIES, JITTER, true_float32
from .problem import DMPCConfig, PreviewProblem, blocks_for

N_SCALARS = 32  # packed per-instance scalars (weights, measured state), see _pack
# slots of the packed scalars
_OMEGA_B, _OMEGA_S, _OMEGA_U, _OMEGA_V, _MU, _G, _RHO = range(7)
_OMEGA_Z = 7  # 3 slots
_C0 = 10  # 6 slots: (pos, vel, acc) x (x, y)
_Z0 = 16  # 3 slots
NUM_WARPS = 8  # Triton warps per program (one instance), by default
WARP_COUNTS = (1, 2, 4, 8, 16, 32)  # what num_warps may be (Triton: a power of two)


def pad_size(n: int) -> int:
    """The power of two (at least 16, Triton's smallest dot) that holds n steps."""
    return max(16, 1 << (int(n) - 1).bit_length())


def check_config(cfg: DMPCConfig) -> None:
    """Raise ConfigError unless the fused kernel implements ``cfg``'s settings: the check
    :class:`DMPCConfig` makes of ``kernel="fused"`` (:data:`FUSED_KERNEL_SETTINGS`), whatever
    ``cfg.kernel`` says."""
    dataclasses.replace(cfg, kernel="fused")


# ----------------------------------------------------------------------------- tiles
class _Grid(NamedTuple):
    """Constant tiles of one padded size P: iota, masks and the jerk -> state maps."""

    P: int
    r: jnp.ndarray  # (P,) int32 iota
    eye: jnp.ndarray  # (P, P) float
    tri: jnp.ndarray  # (P, P) lower-triangular ones (cumsum), float
    up: jnp.ndarray  # (P, P) bool, [i, i + 1]: x_{i+1} at i
    down: jnp.ndarray  # (P, P) bool, [i, i - 1]: x_{i-1} at i
    Pp: jnp.ndarray  # (P, P) jerk -> position map (lower triangular Toeplitz)
    Pv: jnp.ndarray
    Pa: jnp.ndarray


def _grid(P: int, dt: float, dtype) -> _Grid:
    r = jax.lax.broadcasted_iota(jnp.int32, (P,), 0)
    i = jax.lax.broadcasted_iota(jnp.int32, (P, P), 0)
    j = jax.lax.broadcasted_iota(jnp.int32, (P, P), 1)
    lower = j <= i
    m = (i - j).astype(dtype)  # steps between jerk j and previewed step i + 1, minus one
    # A^m B of the constant-jerk integrator (preview.integrator): acc dt, vel dt^2 (m + 1/2),
    # pos dt^3 (1/6 + m/2 + m^2/2)
    Pa = jnp.where(lower, dt, 0.0).astype(dtype)
    Pv = jnp.where(lower, dt * dt * (m + 0.5), 0.0).astype(dtype)
    Pp = jnp.where(lower, dt**3 * (1.0 / 6.0 + 0.5 * m + 0.5 * m * m), 0.0).astype(dtype)
    return _Grid(
        P, r, jnp.where(i == j, 1.0, 0.0).astype(dtype), jnp.where(lower, 1.0, 0.0).astype(dtype),
        j == i + 1, j == i - 1, Pp, Pv, Pa,
    )  # fmt: skip


class _Ctx(NamedTuple):
    """One instance's static context: the balance grid (n_b steps), the slippage grid (n_s),
    the coupled size, and the matrix-product precision."""

    gb: _Grid
    gs: _Grid
    PC: int
    n_b: int
    n_s: int
    n: int
    dt: float
    dot: object


def _ctx(cfg: DMPCConfig, dtype, dot) -> _Ctx:
    PB, PS = pad_size(cfg.n_b), pad_size(cfg.n_s)
    return _Ctx(
        _grid(PB, cfg.dt, dtype), _grid(PS, cfg.dt, dtype), min(PB, PS),
        cfg.n_b, cfg.n_s, cfg.n_couple, cfg.dt, dot,
    )  # fmt: skip


def _mv(M, x):
    """M x for x (P,) or (P, k), as broadcasts and sums (no dot: k may be 2), one column of x
    at a time: a (P, P, k) broadcast would put k times the tile in registers (BENCHMARKS.md,
    "The fused kernel", fourth session)."""
    if x.ndim == 1:
        return jnp.sum(M * x[None, :], axis=1)
    return jnp.stack([_mv(M, _col(x, j)) for j in range(x.shape[1])], axis=-1)


def _mtv(M, x):
    """M^T x, as :func:`_mv`."""
    if x.ndim == 1:
        return jnp.sum(M * x[:, None], axis=0)
    return jnp.stack([_mtv(M, _col(x, j)) for j in range(x.shape[1])], axis=-1)


def _mm(ctx: _Ctx, A, B):
    return jnp.dot(A, B, precision=ctx.dot)


def _all(x):
    """jnp.all as a min (Triton has no reduce_and)."""
    return jnp.min(jnp.where(x, 1.0, 0.0)) > 0


def _any(x):
    return jnp.max(jnp.where(x, 1.0, 0.0)) > 0


def _col(x, j):
    """x[:, j] for a static j, as a masked sum (Triton has no slice)."""
    c = jax.lax.broadcasted_iota(jnp.int32, x.shape, 1)
    return jnp.sum(jnp.where(c == j, x, 0.0), axis=1)


def _restrict(x, PC: int):
    """The first PC entries of x, shape (P,) or (P, 2) (a masked sum: no slice)."""
    P = x.shape[0]
    if P == PC:
        return x
    sel = jax.lax.broadcasted_iota(jnp.int32, (PC, P), 0) == jax.lax.broadcasted_iota(
        jnp.int32, (PC, P), 1
    )
    if x.ndim == 1:
        return jnp.sum(jnp.where(sel, x[None, :], 0.0), axis=1)
    return jnp.sum(jnp.where(sel[:, :, None], x[None, :, :], 0.0), axis=1)


def _mask(g: _Grid, n: int):
    return g.r < n


def _mask2(g: _Grid, n: int):
    m = g.r < n
    return m[:, None] & m[None, :]


def _norm(*xs):
    return jnp.sqrt(sum(jnp.sum(x * x) for x in xs))


class _Prev(NamedTuple):
    pos: jnp.ndarray
    vel: jnp.ndarray
    acc: jnp.ndarray


def _preview(ctx: _Ctx, g: _Grid, x0, jerks) -> _Prev:
    """preview.preview from x0 = (pos, vel, acc), each () or (2,), over g.P steps."""
    k = (g.r + 1).astype(jerks.dtype) * ctx.dt  # time of step i + 1
    p0, v0, a0 = x0
    if jerks.ndim == 2:  # explicit ranks (the package traces with rank promotion "raise")
        k = k[:, None]
        p0, v0, a0 = p0[None, :], v0[None, :], a0[None, :]
    pos = p0 + k * v0 + 0.5 * k * k * a0 + _mv(g.Pp, jerks)
    vel = v0 + k * a0 + _mv(g.Pv, jerks)
    acc = a0 + _mv(g.Pa, jerks)
    return _Prev(pos, vel, acc)


class _Problem(NamedTuple):
    """One instance's problem in tiles."""

    omega_b: jnp.ndarray
    omega_s: jnp.ndarray
    omega_u: jnp.ndarray
    omega_v: jnp.ndarray
    mu: jnp.ndarray
    g: jnp.ndarray
    Omega_z: tuple
    c0: tuple  # (pos, vel, acc), each (2,)
    z0: tuple  # (pos, vel, acc), each ()
    zmp: jnp.ndarray  # (PB, 2)
    zref: jnp.ndarray  # (PB, 4): pos, vel, acc, 0


def _unpack(scal, zmp, zref) -> _Problem:
    idx = jax.lax.broadcasted_iota(jnp.int32, scal.shape, 0)

    def at(i):
        return jnp.sum(jnp.where(idx == i, scal, 0.0))

    two = jax.lax.broadcasted_iota(jnp.int32, (2,), 0)

    def pair(i):  # no stack of scalars (Triton)
        return jnp.where(two == 0, at(i), at(i + 1))

    return _Problem(
        at(_OMEGA_B), at(_OMEGA_S), at(_OMEGA_U), at(_OMEGA_V), at(_MU), at(_G),
        tuple(at(_OMEGA_Z + j) for j in range(3)),
        (pair(_C0), pair(_C0 + 2), pair(_C0 + 4)),
        tuple(at(_Z0 + j) for j in range(3)),
        zmp, zref,
    )  # fmt: skip


# ----------------------------------------------------------------------------- objectives
def _G_balance(ctx: _Ctx, q: _Problem, U, T):
    g = ctx.gb
    mb = _mask(g, ctx.n_b)
    c = _preview(ctx, g, q.c0, U)
    z = _preview(ctx, g, q.z0, T)
    res = (q.g + z.acc)[:, None] * (q.zmp - c.pos) + z.pos[:, None] * c.acc
    hb = jnp.sum(jnp.where(mb[:, None], res * res, 0.0))
    hz = sum(
        jnp.sum(jnp.where(mb, (q.Omega_z[j] * (x - _col(q.zref, j))) ** 2, 0.0))
        for j, x in enumerate((z.pos, z.vel, z.acc))
    )
    return q.omega_b * hb + q.omega_u * jnp.sum(U * U) + hz


def _G_slippage(ctx: _Ctx, q: _Problem, F, V):
    g = ctx.gs
    ms = _mask(g, ctx.n_s)
    c = _preview(ctx, g, q.c0, F)
    z = _preview(ctx, g, q.z0, V)
    s = q.g + z.acc
    inside = ((s > 0) & (jnp.sum(c.acc * c.acc, axis=-1) < (q.mu * s) ** 2)) | ~ms
    s = jnp.where(inside & ms, s, 1.0)
    ca = jnp.where((inside & ms)[:, None], c.acc, 0.0)
    ratio = jnp.sum(ca * ca, axis=-1) / (q.mu * q.mu * s * s)
    h = jnp.where(inside, -jnp.log1p(-ratio), jnp.inf)
    return q.omega_s * jnp.sum(jnp.where(ms, h, 0.0)) + q.omega_v * jnp.sum(V * V)


def _consensus(ctx: _Ctx, Uc, Tc, Fc, Vc, phi, theta, rho):
    """The coupling terms of (12) with the ADMM penalty, on the coupled steps (size PC)."""
    mc = jax.lax.broadcasted_iota(jnp.int32, (ctx.PC,), 0) < ctx.n
    dU = jnp.where(mc[:, None], Fc - Uc, 0.0)
    dV = jnp.where(mc, Tc - Vc, 0.0)
    quad = jnp.sum(dU * dU) + jnp.sum(dV * dV)
    return jnp.sum(phi * dU) + jnp.sum(theta * dV) + 0.5 * rho * quad


# ----------------------------------------------------------------------------- constraint (2)
def _from_acc(ctx: _Ctx, g: _Grid, a0, acc, m):
    """jerks_from_accelerations, zero beyond m."""
    prev = jnp.sum(jnp.where(g.down, acc[None, :], 0.0), axis=1) + jnp.where(g.r == 0, a0, 0.0)
    return jnp.where(_mask(g, m), (acc - prev) / ctx.dt, 0.0)


def _project(ctx: _Ctx, g: _Grid, a0, V, m, lb):
    acc = jnp.maximum(a0 + ctx.dt * _mv(g.tri, V), lb)
    return _from_acc(ctx, g, a0, acc, m)


# ----------------------------------------------------------------------------- metrics
def _sym_inverse(g: _Grid, M, n, jitter=JITTER, mean_diag=None):
    """spd_inverse of the n x n block of M (padding zero), by sweeping its n pivots
    (``mean_diag``: the Tikhonov term's scale, as for spd_inverse; M's own by default)."""
    m2 = _mask2(g, n)
    M = 0.5 * (M + M.T)
    if mean_diag is None:
        mean_diag = jnp.sum(jnp.where(m2, M * g.eye, 0.0)) / n
    M = jnp.where(m2, M + jitter * mean_diag * g.eye, g.eye)

    def sweep(k, A):
        ek = g.r == k
        col = jnp.sum(jnp.where(ek[None, :], A, 0.0), axis=1)
        row = jnp.sum(jnp.where(ek[:, None], A, 0.0), axis=0)
        p = jnp.sum(jnp.where(ek, col, 0.0))
        p = jnp.where(p > 0, p, jnp.nan)
        An = A - col[:, None] * row[None, :] / p
        An = jnp.where(ek[:, None], row[None, :] / p, An)
        An = jnp.where(ek[None, :], col[:, None] / p, An)
        return jnp.where(ek[:, None] & ek[None, :], -1.0 / p, An)

    return jnp.where(m2, -jax.lax.fori_loop(0, n, sweep, M), 0.0)


def _sym_inverse_guarded(g: _Grid, M, n, mean_diag=None):
    """spd_inverse_guarded: retried with a larger Tikhonov term while not finite and positive.
    One sweep in the loop's body serves the first try (k = 0, M itself) and the retries, so
    the kernel holds one inverse's state, not two. ``mean_diag`` as for spd_inverse_guarded
    (the first try's term and the retries' scale; M's own mean diagonal by default)."""
    diag_mask = _mask2(g, n) & (g.eye > 0)
    given = mean_diag
    if mean_diag is None:
        mean_diag = jnp.sum(jnp.where(diag_mask, M, 0.0)) / n

    def bad(X):
        finite = _all(jnp.isfinite(X))
        pos = _all(jnp.where(diag_mask, X, 1.0) > 0)
        return ~(finite & pos)

    def attempt(c):
        _, k = c
        j = JITTER * GUARD_FACTOR ** k.astype(M.dtype)
        Mk = jnp.where(k > 0, M + j * mean_diag * jnp.where(diag_mask, 1.0, 0.0), M)
        return _sym_inverse(g, Mk, n, mean_diag=given), k + 1

    X, _ = jax.lax.while_loop(
        lambda c: (c[1] == 0) | (bad(c[0]) & (c[1] <= GUARD_RETRIES)),
        attempt,
        (jnp.zeros_like(M), jnp.int32(0)),
    )
    return X


class _Metrics(NamedTuple):
    iA: jnp.ndarray  # balance grid
    AiB: tuple
    B: tuple
    iS: jnp.ndarray
    iP: jnp.ndarray  # slippage grid
    iV: jnp.ndarray


def _height_grams(ctx: _Ctx):
    """Three (PB, PB) tiles: P^T P of the jerk -> position, velocity and acceleration maps
    on the n_b steps. They depend on the config alone, so :func:`solve_batch` forms them once
    per batch, outside the kernel (every program reads the same three tiles), and no program
    spends its registers on the three products (BENCHMARKS.md, "The fused kernel", fourth
    session)."""
    g = ctx.gb
    m2 = _mask2(g, ctx.n_b)
    maps = [jnp.where(m2, P, 0.0) for P in (g.Pp, g.Pv, g.Pa)]
    return tuple(_mm(ctx, P.T, P) for P in maps)  # no stack: Triton wants sizes 2^k


def _height_hessian(q: _Problem, grams):
    """The height-tracking Hessian sum_j 2 Omega_z[j]^2 P_j^T P_j from the Gram tiles."""
    return sum(2 * q.Omega_z[j] ** 2 * grams[j] for j in range(3))


def _accel_coords(ctx: _Ctx, g: _Grid, K, n):
    return jnp.where(_mask2(g, n), (ctx.dt * ctx.dt) * _mm(ctx, _mm(ctx, g.tri, K), g.tri.T), 0.0)


def _metrics(ctx: _Ctx, q: _Problem, Hz, U, T, F, V, rho) -> _Metrics:
    """preconditioning.build (scheme "admm") at the iterate (U, T, F, V)."""
    gb, gs = ctx.gb, ctx.gs
    mb2, ms2 = _mask2(gb, ctx.n_b), _mask2(gs, ctx.n_s)
    ms = _mask(gs, ctx.n_s)
    Ic_b = jnp.where(_mask2(gb, ctx.n), gb.eye, 0.0)
    Ic_s = jnp.where(_mask2(gs, ctx.n), gs.eye, 0.0)
    c = _preview(ctx, gb, q.c0, U)
    z = _preview(ctx, gb, q.z0, T)
    Pp, Pa = jnp.where(mb2, gb.Pp, 0.0), jnp.where(mb2, gb.Pa, 0.0)
    # J and K scaled by sqrt(2 omega_b). S by the subtraction C - sum B^T A^-1 B: the library
    # forms it by the Woodbury identity (preconditioning._balance_parts, 2026-12-25), equal in
    # exact arithmetic (float64: within the tests' FLOAT64_RTOL)
    sb = jnp.sqrt(2 * q.omega_b)
    J = sb * (-(q.g + z.acc)[:, None] * Pp + z.pos[:, None] * Pa)
    A = _mm(ctx, J.T, J) + 2 * q.omega_u * jnp.where(mb2, gb.eye, 0.0)
    A = A + rho * Ic_b
    C = Hz + rho * Ic_b
    Bs = []
    for ax in range(2):
        K = (_col(q.zmp, ax) - _col(c.pos, ax))[:, None] * Pa + _col(c.acc, ax)[:, None] * Pp
        K = sb * K
        C = C + _mm(ctx, K.T, K)
        Bs.append(_mm(ctx, J.T, K))
    # slippage curvatures (preconditioning.slippage_curvature) on the n_s steps
    cs = _preview(ctx, gs, q.c0, F)
    zs = _preview(ctx, gs, q.z0, V)
    s = jnp.where(ms, q.g + zs.acc, 1.0)
    ca = jnp.where(ms[:, None], cs.acc, 0.0)
    ratio = jnp.clip(jnp.sum(ca * ca, axis=-1) / (q.mu * q.mu * s * s), 0.0, 0.99)
    one_m = 1.0 - ratio
    k_c = 2.0 / (q.mu * q.mu * s * s * one_m) + 4.0 * ratio / (q.mu * q.mu * s * s * one_m**2)
    qq = ratio * s * s
    k_z = 6.0 * qq / (s**4 * one_m) + 4.0 * qq * qq / (s**6 * one_m**2)
    Pas = jnp.where(ms2, gs.Pa, 0.0)
    M_P = _mm(ctx, Pas.T, jnp.where(ms, q.omega_s * k_c, 0.0)[:, None] * Pas) + rho * Ic_s
    M_V = _mm(ctx, Pas.T, jnp.where(ms, q.omega_s * k_z, 0.0)[:, None] * Pas)
    M_V = M_V + 2 * q.omega_v * jnp.where(ms2, gs.eye, 0.0) + rho * Ic_s
    iA = _sym_inverse(gb, A, ctx.n_b)
    AiB = tuple(_mm(ctx, iA, Bs[ax]) for ax in range(2))
    S = C - sum(_mm(ctx, Bs[ax].T, AiB[ax]) for ax in range(2))
    # S's Tikhonov scale is C's mean diagonal (preconditioning.balance_schur: it bounds S's)
    c_mean = jnp.sum(jnp.where(mb2, C * gb.eye, 0.0)) / ctx.n_b
    iS = _sym_inverse_guarded(gb, S, ctx.n_b, mean_diag=c_mean)
    iP, iV = _sym_inverse(gs, M_P, ctx.n_s), _sym_inverse(gs, M_V, ctx.n_s)
    return _Metrics(iA, AiB, tuple(Bs), iS, iP, iV)


# ----------------------------------------------------------------------------- directions
def _sweep_active(g: _Grid, K, b, active):
    diag = jnp.sum(K * g.eye, axis=1)
    floor = pc.PIVOT_FLOOR * jnp.max(diag)

    def body(c):
        K, b, left, swept = c
        k = jnp.argmax(jnp.where(left, 1.0, 0.0))
        ek = g.r == k
        col = jnp.sum(jnp.where(ek[None, :], K, 0.0), axis=1)
        row = jnp.sum(jnp.where(ek[:, None], K, 0.0), axis=0)
        p = jnp.sum(jnp.where(ek, col, 0.0))
        ok = p > floor
        p = jnp.where(ok, p, 1.0)
        bk = jnp.sum(jnp.where(ek, b, 0.0))
        Kn = K - col[:, None] * row[None, :] / p
        Kn = jnp.where(ek[:, None], row[None, :] / p, Kn)
        Kn = jnp.where(ek[None, :], col[:, None] / p, Kn)
        Kn = jnp.where(ek[:, None] & ek[None, :], -1.0 / p, Kn)
        bn = jnp.where(ek, bk / p, b - col * bk / p)
        return (
            jnp.where(ok, Kn, K), jnp.where(ok, bn, b), left & ~ek, swept | (ek & ok)
        )  # fmt: skip

    _, b, _, swept = jax.lax.while_loop(
        lambda c: _any(c[2]), body, (K, b, active, jnp.zeros_like(active))
    )
    return b, swept


def _two_metric(ctx: _Ctx, g: _Grid, K, m, a0, v, gv, dh, dv, lb, couple=None):
    """preconditioning.two_metric over the first m steps of grid g; K the inverse metric
    of v in jerks (iS, iV), carried to acceleration coordinates (Ky_b, Ky_s) only where
    some acceleration is bound-active (two products a program seldom needs)."""
    y = a0 + ctx.dt * _mv(g.tri, v)
    gy = (gv - jnp.sum(jnp.where(g.up, gv[None, :], 0.0), axis=1)) / ctx.dt
    active = (y <= lb + pc.EPS_ACTIVE) & (gy > 0) & _mask(g, m)

    def correct(c):
        dh, dv, entered = c
        Ky = _accel_coords(ctx, g, K, m)
        diagK = jnp.sum(Ky * g.eye, axis=1)
        b, swept = _sweep_active(g, Ky, ctx.dt * _mv(g.tri, dv), active)
        dy = jnp.where(swept, jnp.maximum(-diagK * gy, lb - y), b)
        dy = jnp.where(_mask(g, m), dy, 0.0)
        dv = _from_acc(ctx, g, 0.0, dy, m)
        if couple is not None:
            dh = couple(dh, jnp.where(swept, b, 0.0))
        return dh, dv, ~entered  # False: one pass (a traced value, for Triton's yield)

    dh, dv, _ = jax.lax.while_loop(lambda c: c[2], correct, (dh, dv, _any(active)))
    return dh, dv


def _balance_direction(ctx: _Ctx, mt: _Metrics, q, T, gU, gT, lb):
    g = ctx.gb
    a = _mv(mt.iA, gU)  # (PB, 2)
    rhs = gT - sum(_mtv(mt.B[ax], _col(a, ax)) for ax in range(2))
    dT = _mv(mt.iS, rhs)
    dU = a - jnp.stack([_mv(mt.AiB[ax], dT) for ax in range(2)], axis=-1)
    dU, dT = -dU, -dT

    def couple(dU, zI):
        dTh = _mv(mt.iS, ctx.dt * _mtv(g.tri, zI))
        return dU + jnp.stack([_mv(mt.AiB[ax], dTh) for ax in range(2)], axis=-1)

    return _two_metric(ctx, g, mt.iS, ctx.n_b, q.z0[2], T, gT, dU, dT, lb, couple)


def _slippage_direction(ctx: _Ctx, mt: _Metrics, q, V, gP, gV, lb):
    dP, dV = -_mv(mt.iP, gP), -_mv(mt.iV, gV)
    return _two_metric(ctx, ctx.gs, mt.iV, ctx.n_s, q.z0[2], V, gV, dP, dV, lb)


# ----------------------------------------------------------------------------- one step
def _step(cfg, fun, h, v, direction, project, cap=None):
    """dual_decomposition._projected_step itself (its operations lower to Triton), on a
    cost without an auxiliary value."""

    def fun_aux(a, b):
        J = fun(a, b)
        return J, J

    return dd._projected_step(fun_aux, (h, v), direction, project, cfg, cap)


class _State(NamedTuple):
    U: jnp.ndarray  # (PB, 2)
    T: jnp.ndarray  # (PB,)
    F: jnp.ndarray  # (PS, 2)
    V: jnp.ndarray  # (PS,)
    phi: jnp.ndarray  # (PC, 2)
    theta: jnp.ndarray  # (PC,)
    rho: jnp.ndarray  # ()


def _iterate(cfg: DMPCConfig, ctx: _Ctx, q: _Problem, mt: _Metrics, s: _State):
    """dual_decomposition._iterate, scheme "admm"."""
    gb, gs, PC = ctx.gb, ctx.gs, ctx.PC
    mc = jax.lax.broadcasted_iota(jnp.int32, (PC,), 0) < ctx.n
    lb = -q.g + cfg.accel_margin
    a0 = q.z0[2]
    proj_b = lambda V: _project(ctx, gb, a0, V, ctx.n_b, lb)  # noqa: E731
    proj_s = lambda V: _project(ctx, gs, a0, V, ctx.n_s, lb)  # noqa: E731
    Fc0, Vc0 = _restrict(s.F, PC), _restrict(s.V, PC)

    def fb(U, T):
        cons = _consensus(ctx, _restrict(U, PC), _restrict(T, PC), Fc0, Vc0, s.phi, s.theta, s.rho)
        return _G_balance(ctx, q, U, T) + cons

    dir_b = lambda gU, gT: _balance_direction(ctx, mt, q, s.T, gU, gT, lb)  # noqa: E731
    sb = _step(cfg, fb, s.U, s.T, dir_b, proj_b)
    U, T = sb.x
    Uc, Tc = _restrict(U, PC), _restrict(T, PC)
    a = cfg.admm_relaxation  # over-relaxed copies, as the slippage block sees them
    Uc_r = a * Uc + (1 - a) * Fc0
    Tc_r = a * Tc + (1 - a) * Vc0

    def fs(F, V):
        cons = _consensus(
            ctx, Uc_r, Tc_r, _restrict(F, PC), _restrict(V, PC), s.phi, s.theta, s.rho
        )
        return _G_slippage(ctx, q, F, V) + cons

    c_now = _mv(gs.Pa, s.F) + q.c0[2][None, :]
    z_now = _mv(gs.Pa, s.V) + q.z0[2]
    ms = _mask(gs, ctx.n_s)

    def cap(dP, dV):  # objectives.cone_step_limit along the scaled direction
        dc, dz = _mv(gs.Pa, dP), _mv(gs.Pa, dV)
        s_ = q.g + z_now
        m2 = q.mu * q.mu
        A = jnp.sum(dc * dc, -1) - m2 * dz * dz
        B = jnp.sum(c_now * dc, -1) - m2 * s_ * dz
        C = jnp.sum(c_now * c_now, -1) - m2 * s_ * s_
        alpha = jnp.where(ms, obj.cone_exit(A, B, C), jnp.inf)
        return dd.CONE_STEP_FRACTION * jnp.min(alpha)

    dir_s = lambda gP, gV: _slippage_direction(ctx, mt, q, s.V, gP, gV, lb)  # noqa: E731
    ss = _step(cfg, fs, s.F, s.V, dir_s, proj_s, cap)
    F, V = ss.x
    Fc, Vc = _restrict(F, PC), _restrict(V, PC)
    phi = s.phi + s.rho * jnp.where(mc[:, None], Fc - Uc_r, 0.0)
    theta = s.theta + s.rho * jnp.where(mc, Tc_r - Vc, 0.0)
    rho = s.rho
    dFU = jnp.where(mc[:, None], Fc - Uc, 0.0)
    dTV = jnp.where(mc, Tc - Vc, 0.0)
    if cfg.admm_adaptive:
        r_pri = _norm(dFU, dTV)
        r_dual = s.rho * _norm(jnp.where(mc[:, None], Fc - Fc0, 0.0), jnp.where(mc, Vc - Vc0, 0.0))
        rho = jnp.where(
            r_pri > dd.ADMM_BALANCE * r_dual,
            rho * dd.ADMM_FACTOR,
            jnp.where(r_dual > dd.ADMM_BALANCE * r_pri, rho / dd.ADMM_FACTOR, rho),
        )
    new = _State(U, T, F, V, phi, theta, rho)
    ru = _norm(dFU) / jnp.maximum(_norm(jnp.where(mc[:, None], Uc, 0.0)), dd.CONSENSUS_FLOOR)
    rv = _norm(dTV) / jnp.maximum(_norm(jnp.where(mc, Tc, 0.0)), dd.CONSENSUS_FLOOR)
    return new, (ru, rv, sb.stat, ss.stat), sb.failed | ss.failed, (sb.flat, ss.flat)


def _solve_tiles(cfg: DMPCConfig, ctx: _Ctx, q: _Problem, s0: _State, skip, grams):
    """dual_decomposition.solve's loop on one instance's tiles: (state, done, k, failed);
    ``grams``: :func:`_height_grams`."""
    Hz = _height_hessian(q, grams)
    period = cfg.metric_period
    first = cfg.metric_first_blocks
    n_blocks = int(blocks_for(cfg, cfg.max_iter))

    def length(b):  # block b's iterations: the first blocks', then the period
        n = jnp.int32(period)
        for i, f in enumerate(first):
            n = jnp.where(b == i, jnp.int32(f), n)
        return n

    def body(mt, c):
        s, done, k, failed, it = c
        new, (ru, rv, stat_b, stat_s), ls_fail, (flat_b, flat_s) = _iterate(cfg, ctx, q, mt, s)
        frozen = done | (it >= cfg.max_iter)
        change = _norm(new.U - s.U, new.T - s.T, new.F - s.F, new.V - s.V) / jnp.maximum(
            _norm(new.U, new.T, new.F, new.V), dd.CONSENSUS_FLOOR
        )
        new = jax.tree.map(lambda a, b: jnp.where(frozen, a, b), s, new)
        failed = failed | (ls_fail & ~frozen)
        conv = (
            (ru < cfg.tol_consensus)
            & (rv < cfg.tol_consensus)
            & ((stat_b < cfg.tol_stationarity) | flat_b)
            & ((stat_s < cfg.tol_stationarity) | flat_s)
            & ((change < cfg.tol_stationarity) | (flat_b & flat_s))
        )
        k = jnp.where(frozen, k, k + 1)
        return new, done | (conv & ~frozen), k, failed, it + 1

    def block(c):
        inner, b = c
        s = inner[0]
        mt = _metrics(ctx, q, Hz, s.U, s.T, s.F, s.V, s.rho)
        n = length(b) if first else period  # no first blocks: the loop of a static length
        inner = jax.lax.fori_loop(0, n, lambda _, x: body(mt, x), inner)
        return inner, b + 1

    carry0 = (s0, skip, jnp.int32(0), jnp.asarray(False), jnp.int32(0))
    (s, done, k, failed, _), _ = jax.lax.while_loop(
        lambda c: (~c[0][1]) & (c[1] < n_blocks), block, (carry0, jnp.int32(0))
    )
    return s, done, k, failed


# ----------------------------------------------------------------------------- I/O
def _pack(p: PreviewProblem, rho) -> jnp.ndarray:
    """One instance's scalars as a (N_SCALARS,) vector (the slots above)."""
    w = p.weights
    head = jnp.stack([w.omega_b, w.omega_s, w.omega_u, w.omega_v, w.mu, w.gravity, rho])
    vals = jnp.concatenate([head, w.Omega_z, p.c0.reshape(-1), p.z0])
    return jnp.concatenate([vals, jnp.zeros(N_SCALARS - vals.shape[0], vals.dtype)])


def _inputs(cfg: DMPCConfig, batch: PreviewProblem, s0: dd.DMPCState):
    scal = jax.vmap(_pack)(batch, s0.rho)
    return (
        scal, batch.zmp_ref, batch.z_ref, s0.U, s0.Theta, s0.Phi, s0.V, s0.phi, s0.theta
    )  # fmt: skip


def _layout(cfg: DMPCConfig):
    """(rows, columns, padded rows, padded columns) of zmp, zref, U, T, F, V, phi, theta."""
    N, nb, ns, n = cfg.n_preview, cfg.n_b, cfg.n_s, cfg.n_couple
    PB, PS = pad_size(nb), pad_size(ns)
    PC = min(PB, PS)
    return [
        (min(N, PB), 2, PB, 2), (min(N, PB), 3, PB, 4), (nb, 2, PB, 2), (nb, 0, PB, 0),
        (ns, 2, PS, 2), (ns, 0, PS, 0), (n, 2, PC, 2), (n, 0, PC, 0),
    ]  # fmt: skip


def _instance(cfg: DMPCConfig, dot, grams, scal, zmp, zref, U, T, F, V, phi, theta, skip):
    """The whole solve of one instance on padded tiles; returns the padded state and info.
    ``grams``: :func:`_height_grams`, the same for every instance."""
    dtype = scal.dtype
    ctx = _ctx(cfg, dtype, dot)
    q = _unpack(scal, zmp, zref)
    idx = jax.lax.broadcasted_iota(jnp.int32, scal.shape, 0)
    rho = jnp.sum(jnp.where(idx == _RHO, scal, 0.0))
    s0 = _State(U, T, F, V, phi, theta, rho)
    s, done, k, failed = _solve_tiles(cfg, ctx, q, s0, skip, grams)
    info = (
        jnp.where(idx == 0, k.astype(dtype), jnp.where(idx == 1, done.astype(dtype), 0.0))
        + jnp.where(idx == 2, failed.astype(dtype), 0.0)
        + jnp.where(idx == 3, s.rho, 0.0)
    )
    return (s.U, s.T, s.F, s.V, s.phi, s.theta), info


def _pad_to(x, rows, P, bcols):
    x = x[:, :rows]
    pad = [(0, P - rows)] + ([(0, bcols - x.shape[2])] if x.ndim == 3 else [])
    return jnp.pad(x, [(0, 0)] + pad)


def _grams(cfg: DMPCConfig, dtype):
    """:func:`_height_grams` of ``cfg``, by XLA (true products), once for a whole batch."""
    return _height_grams(_ctx(cfg, dtype, "highest"))


def _run_xla(cfg: DMPCConfig, dot, ins, skip):
    scal, rest = ins[0], ins[1:]
    grams = _grams(cfg, scal.dtype)
    padded = [
        _pad_to(x, rows, P, bc) for x, (rows, _, P, bc) in zip(rest, _layout(cfg), strict=True)
    ]
    # On the CPU in chunks of at most CPU_CHUNK: XLA:CPU (jaxlib 0.10.2) miscomputes this
    # code's vmap from 64 instances on (a reduction feeding a product feeding a dot: 3-4 %
    # off, deterministic; experiments/xla_cpu_vmap_bug.py), and chunks also keep the
    # batched-LAPACK guard of jaxdmpc.batching
    inst = chunked_vmap(lambda a: _instance(cfg, dot, grams, *a), default_chunk())
    outs, info = inst((scal, *padded, skip))
    lay = _layout(cfg)[2:]
    return tuple(o[:, :rows] for o, (rows, *_) in zip(outs, lay, strict=True)), info


def _run_pallas(cfg: DMPCConfig, dot, ins, skip, interpret: bool, num_warps: int):
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    B = ins[0].shape[0]
    dtype = ins[0].dtype
    lay = _layout(cfg)
    scal = jnp.concatenate(
        [ins[0][:, : N_SCALARS - 1], skip.astype(dtype)[:, None]], axis=1
    )  # the last slot carries skip
    PB = pad_size(cfg.n_b)
    arrays = (scal,) + tuple(ins[1:]) + _grams(cfg, dtype)  # the three Gram tiles last

    def spec(P, bcols):
        if bcols:
            return pl.BlockSpec((1, P, bcols), lambda i: (i, 0, 0))
        return pl.BlockSpec((1, P), lambda i: (i, 0))

    in_specs = [pl.BlockSpec((1, N_SCALARS), lambda i: (i, 0))] + [spec(P, bc) for *_, P, bc in lay]
    in_specs += [pl.BlockSpec((PB, PB), lambda i: (0, 0))] * 3  # every program: the same
    out_lay = lay[2:]
    out_specs = [spec(P, bc) for *_, P, bc in out_lay]
    out_specs.append(pl.BlockSpec((1, N_SCALARS), lambda i: (i, 0)))
    out_shape = [
        jax.ShapeDtypeStruct((B, rows) + ((c,) if c else ()), dtype) for rows, c, _, _ in out_lay
    ] + [jax.ShapeDtypeStruct((B, N_SCALARS), dtype)]

    def masks(rows, cols, P, bcols):
        r = jax.lax.broadcasted_iota(jnp.int32, (1, P) + ((bcols,) if bcols else ()), 1)
        m = r < rows
        if bcols:
            c = jax.lax.broadcasted_iota(jnp.int32, (1, P, bcols), 2)
            m = m & (c < cols)
        return m

    def kernel(*refs):
        in_refs, out_refs = refs[: len(arrays)], refs[len(arrays) :]
        sc = in_refs[0][0]
        ix = jax.lax.broadcasted_iota(jnp.int32, sc.shape, 0)
        skip_i = jnp.sum(jnp.where(ix == N_SCALARS - 1, sc, 0.0)) > 0
        tiles = [
            plt.load(ref, mask=masks(*w), other=0.0)[0]
            for ref, w in zip(in_refs[1:-3], lay, strict=True)
        ]
        grams = tuple(ref[...] for ref in in_refs[-3:])
        outs, info = _instance(cfg, dot, grams, sc, *tiles, skip_i)
        for ref, val, w in zip(out_refs[:-1], outs, out_lay, strict=True):
            plt.store(ref, val[None], mask=masks(*w))
        out_refs[-1][0] = info

    res = pl.pallas_call(
        kernel,
        grid=(B,),
        in_specs=in_specs,
        out_specs=out_specs,
        out_shape=out_shape,
        interpret=interpret,
        compiler_params=plt.CompilerParams(num_warps=num_warps),
    )(*arrays)
    return res[:-1], res[-1]


# The kernel's matrix products (metric refreshes): true float32 ("highest", Triton's IEEE
# inputs, on the CUDA cores), or three TF32 passes on the tensor cores (about float32's
# accuracy; Triton's "tf32x3").
DOT_PRECISIONS = {
    "highest": "highest",
    "tf32x3": jax.lax.DotAlgorithmPreset.TF32_TF32_F32_X3,
}


@true_float32
def solve_batch(
    cfg: DMPCConfig,
    batch: PreviewProblem,
    init: dd.DMPCState | None = None,
    active=None,
    *,
    method: str = "auto",
    interpret: bool | None = None,
    dot: str = "highest",
    num_warps: int = NUM_WARPS,
) -> dd.DMPCSolution:
    """dual_decomposition.solve of a stacked batch, its iterations in the fused kernel.

    Args:
      cfg: a :class:`DMPCConfig` the kernel implements (:func:`check_config`).
      batch: stacked :class:`PreviewProblem` (leading axis B).
      init: optional stacked :class:`DMPCState` (warm starts); default the first guess.
      active: optional (B,) booleans; False runs no iteration (as in ``solve``).
      method: ``"pallas"`` (the kernel), ``"xla"`` (the same per-instance code vmapped by
        XLA, no kernel) or ``"auto"`` (pallas on a GPU, xla elsewhere).
      interpret: run the Pallas kernel in interpret mode (default: off a GPU only).
      dot: the precision of the kernel's matrix products, a key of ``DOT_PRECISIONS``
        ("tf32x3" lowers for a GPU only).
      num_warps: Triton warps per program (one instance), a power of two from 1 to 32.

    Returns:
      a stacked :class:`DMPCSolution` with ``log`` None.
    """
    check_config(cfg)
    if method not in ("auto", "pallas", "xla"):
        raise ConfigError("method", method, "'auto', 'pallas' or 'xla'")
    if dot not in DOT_PRECISIONS:
        raise ConfigError("dot", dot, f"one of {sorted(DOT_PRECISIONS)}")
    if num_warps not in WARP_COUNTS:
        raise ConfigError("num_warps", num_warps, f"one of {list(WARP_COUNTS)}")
    on_gpu = jax.default_backend() == "gpu"
    if method == "auto":
        method = "pallas" if on_gpu else "xla"
    if interpret is None:
        interpret = not on_gpu
    if dot != "highest" and (method == "xla" or interpret) and not on_gpu:
        raise ConfigError("dot", dot, "'highest' off a GPU (three TF32 passes need one)")
    chunk = default_chunk()
    s0 = chunked_vmap(lambda p: dd.init_state(cfg, p), chunk)(batch) if init is None else init
    B = batch.c0.shape[0]
    skip = jnp.zeros((B,), bool) if active is None else ~jnp.asarray(active, bool)
    ins = _inputs(cfg, batch, s0)
    prec = DOT_PRECISIONS[dot]
    if method == "xla":
        outs, info = _run_xla(cfg, prec, ins, skip)
    else:
        outs, info = _run_pallas(cfg, prec, ins, skip, interpret, num_warps)
    s = dd.DMPCState(*outs, info[:, 3])
    k = info[:, 0].astype(jnp.int32)
    done, failed = info[:, 1] > 0, info[:, 2] > 0
    return chunked_vmap(lambda a: dd.finish(cfg, *a, None), chunk)(
        (batch, s0, s, done, k, failed, skip)
    )


def solve(
    cfg: DMPCConfig,
    p: PreviewProblem,
    init: dd.DMPCState | None = None,
    active=None,
    *,
    method: str = "auto",
    interpret: bool | None = None,
    dot: str = "highest",
    num_warps: int = NUM_WARPS,
) -> dd.DMPCSolution:
    """One instance: the drop-in for :func:`jaxdmpc.dual_decomposition.solve` (``log`` None).

    ``jax.vmap`` of it is :func:`solve_batch` of the batch (a custom vmap rule): one
    program per instance on a grid of the batch's size. (Pallas' own batching rule would
    put a vmapped batch on the kernel's second grid axis, which CUDA caps at 65535.)
    Arguments as in :func:`solve_batch`, unbatched. Not differentiable.
    """
    check_config(cfg)
    f = _solve_one(cfg, method, interpret, dot, num_warps)
    return f(p, init, active)


@functools.cache
def _solve_one(cfg: DMPCConfig, method, interpret, dot, num_warps):
    kw = dict(method=method, interpret=interpret, dot=dot, num_warps=num_warps)

    def lead(x):
        return jnp.asarray(x)[None]

    @jax.custom_batching.custom_vmap
    def one(p, init, active):
        act = None if active is None else lead(jnp.asarray(active, bool))
        init1 = None if init is None else jax.tree.map(lead, init)
        sol = solve_batch(cfg, jax.tree.map(lead, p), init1, act, **kw)
        return jax.tree.map(lambda x: x[0], sol)

    @one.def_vmap
    def _rule(axis_size, in_batched, p, init, active):
        def bcast(tree, batched):
            return jax.tree.map(
                lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)),
                tree,
                batched,
            )

        pb, ib, ab = in_batched
        p = bcast(p, pb)
        init = None if init is None else bcast(init, ib)
        active = None if active is None else bcast(jnp.asarray(active, bool), ab)
        sol = solve_batch(cfg, p, init, active, **kw)
        return sol, jax.tree.map(lambda _: True, sol)

    return one


def solve_by_kernel(
    cfg: DMPCConfig, p: PreviewProblem, init: dd.DMPCState | None = None, active=None
) -> dd.DMPCSolution:
    """One instance's solve by the code ``cfg.kernel`` names: :func:`solve` (``"fused"``)
    or :func:`jaxdmpc.dual_decomposition.solve` (``"xla"``). What the simulations call;
    vmap it like either."""
    if cfg.kernel == "fused":
        return solve(cfg, p, init, active)
    return dd.solve(cfg, p, init, active)


def kernel_supported(cfg: DMPCConfig) -> bool:
    """Whether :func:`solve_batch` implements ``cfg`` (no error)."""
    try:
        check_config(cfg)
    except ConfigError:
        return False
    return True


__all__ = [
    "solve",
    "solve_batch",
    "check_config",
    "kernel_supported",
    "pad_size",
    "DOT_PRECISIONS",
    "WARP_COUNTS",
    "solve_by_kernel",
]
