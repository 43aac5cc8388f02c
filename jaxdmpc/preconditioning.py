r"""Metrics for the scaled projected gradient of the four subproblems (14).

The balance objective is, for a fixed height trajectory, a least-squares in the horizontal
jerks whose Hessian has a condition number above 1e6 (the divergent mode of the cart-table
model is seen mostly by H^u, omega_u / omega_b ~ 1e-4). A plain gradient step cannot converge
in the paper's "fewer than 30 iterations" on it; a step in the metric of the Gauss-Newton
curvature can. Each metric below is the Gauss-Newton Hessian of its subproblem's cost, built
from the condensed maps (:mod:`jaxdmpc.preview`) at the first guess and rebuilt at the current
iterate every ``dmpc.metric_period`` iterations (default 3):

* U  (13a): 2 omega_b J^T J + 2 omega_u I, J = diag(z) P^acc - diag(g + z'') P^pos (the Jacobian of
  the balance residual, below; its sign matters for the U-Theta blocks B, not for J^T J).
* Theta (13a): 2 sum_j Omega_z,j^2 P_j^T P_j + 2 omega_b sum_axes K^T K,
  K = diag(p^r - c^0) P^acc + diag(c''^0) P^pos.
* Phi (13b): P^acc^T diag(kappa) P^acc, kappa the curvature of omega_s h^s in c''.
* V (13b): P^acc^T diag(kappa_v) P^acc + 2 omega_v I, kappa_v that of omega_s h^s in z''.

For ``scheme="admm"`` each metric gains rho on its coupled entries. The same matrices give the
dual step S = ([M_U^-1]_nn + [M_Phi^-1]_nn)^-1 (and likewise for theta), the Newton step of the
dual function when the subproblems are quadratic. A small Tikhonov term (``JITTER`` times the
mean diagonal, :mod:`jaxdmpc.linalg`) keeps each metric positive definite.

Where constraint (2) binds, a step in one of these metrics followed by the projector (a clip in
acceleration coordinates, another metric) is not a descent method: its fixed points are not the
KKT points of the subproblem, and it stalled 76 % above the optimum on a falling CoM (measured,
BENCHMARKS.md). :func:`two_metric` turns the direction into the two-metric projection of
Bertsekas (1982): in acceleration coordinates y = z''_{1..m}, the bound-active set I = {y_i <=
bound + eps, dJ/dy_i > 0} takes the diagonally scaled gradient step d_I = -diag(K)_I g_I
(stopped at the bound), and the rest of the variables (the horizontal jerks too) the metric's
step with d_I held at zero, d_F = -(M_FF)^-1 g_F = d0_F - K_FI K_II^-1 d0_I (K = M^-1 in those
coordinates, d0 the unconstrained direction). The projected arc then descends and its fixed
points are KKT points. K_II^-1 d0_I is computed by sweeping the active pivots only, in a
``lax.while_loop`` whose length is |I|: no work at all where nothing binds (under ``vmap``,
where nothing binds in the whole batch).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .constraints import vertical_accelerations
from .linalg import JITTER, spd_inverse, spd_inverse_guarded, sweep_pivot
from .objectives import friction_ratio_sq
from .preview import Trajectory, condensed_maps, jerks_from_accelerations


class Metrics(NamedTuple):
    """Factored metrics and dual steps.

    The balance metric [[A, 0, B_x], [0, A, B_y], [B_x^T, B_y^T, C]] over (U_x, U_y, Theta) is
    kept as the inverses of A and of its Schur complement S = C - sum B^T A^-1 B, so that a
    direction costs a few n_b x n_b products; the slippage metric is block diagonal (Phi_x,
    Phi_y share M_P).

    The inverses are formed once per refresh (:func:`jaxdmpc.linalg.spd_inverse`), so that
    each iteration's directions are matrix-vector products. Their Tikhonov terms are scaled by
    mean diagonals formed from the Jacobians' diagonals (:func:`_balance_parts`), so that under
    ``vmap`` on a GPU no trace reads a whole matrix and the batched Cholesky factors each
    matrix as it was formed.

    Attributes:
      iA: shape=(n_b, n_b), A^-1.
      jac: shape=(6, n_b), the diagonals that make B_ax = 2 omega_b J^T K_ax from the
        condensed maps (:func:`balance_jacobian_diagonals`): an iteration applies B^T
        matrix-free (:func:`coupling_transpose`), two products with the constant maps in place
        of reading two n_b x n_b matrices an instance (12.8 KB a float32 instance), and B
        the same way (:func:`coupling`), so that no A^-1 B is stored.
      iS: shape=(n_b, n_b), S^-1, S formed without a subtraction (:func:`_balance_parts`).
      iP: shape=(n_s, n_s), M_P^-1. iV: shape=(n_s, n_s), M_V^-1.
      S_phi: shape=(n, n), dual step for phi. S_theta: shape=(n, n), for theta (both zero
        for ``scheme="admm"``, whose dual step is rho).

    The two-metric step (:func:`two_metric`) reads iS and iV carried to acceleration
    coordinates, dt^2 T iS T^T (T the lower-triangular ones: z'' = z''_0 + dt T Theta); it
    forms them itself, only where (2) binds: stored here, their two cumulative sums cost the
    metric refresh 52 KB an instance of buffer traffic on an H100 (of 643 KB; XLA's listing,
    ``experiments/aot_kernels.py``) where nothing binds, i.e. almost always.
    """

    iA: jnp.ndarray
    jac: jnp.ndarray
    iS: jnp.ndarray
    iP: jnp.ndarray
    iV: jnp.ndarray
    S_phi: jnp.ndarray
    S_theta: jnp.ndarray


# m/s^2: an acceleration within this of the bound of (2), its gradient pushing it out, counts as
# bound-active (float32 rounding of the jerk <-> acceleration maps is ~1e-5 m/s^2 there).
EPS_ACTIVE = 1e-3
# A swept pivot below this fraction of the largest diagonal of K is left free (float32).
PIVOT_FLOOR = 1e-6


def _dot(a, b):
    return jnp.dot(a, b, precision="highest")


_spd_inverse = spd_inverse


def _couple(n_total: int, n: int, rho, dtype):
    d = jnp.concatenate([jnp.ones(n, dtype), jnp.zeros(n_total - n, dtype)])
    return jnp.diag(rho * d)


def slippage_curvature(c_acc, z_acc, mu, g):
    """Curvatures of h^s in c'' (isotropic bound) and in z'', shape=(n,) each."""
    s = g + z_acc
    r = jnp.clip(friction_ratio_sq(c_acc, z_acc, mu, g), 0.0, 0.99)
    one_m = 1.0 - r
    k_c = 2.0 / (mu * mu * s * s * one_m) + 4.0 * r / (mu * mu * s * s * one_m**2)
    q = r * s * s  # ||c''||^2 / mu^2
    k_z = 6.0 * q / (s**4 * one_m) + 4.0 * q * q / (s**6 * one_m**2)
    return k_c, k_z


def height_tracking_hessian(cfg, p) -> jnp.ndarray:
    """Hessian of H^z_{n_b} in Theta (constant), shape=(n_b, n_b)."""
    w = p.weights
    m = condensed_maps(cfg.dt, cfg.n_b)
    Ps = [jnp.asarray(x, p.c0.dtype) for x in (m.u_pos, m.u_vel, m.u_acc)]
    return sum(2 * w.Omega_z[j] ** 2 * _dot(P.T, P) for j, P in enumerate(Ps))


def balance_jacobian_diagonals(cfg, p, c: Trajectory, z: Trajectory) -> jnp.ndarray:
    """The balance residual's Jacobians as diagonals on the condensed maps, shape=(6, n_b).

    Rows (a, b, k_x, k_y, e_x, e_y): J = diag(a) P^pos + diag(b) P^acc (the same for both
    axes) and K_ax = diag(k_ax) P^acc + diag(e_ax) P^pos (:func:`balance_blocks`).
    """
    w = p.weights
    nb = cfg.n_b
    k = p.zmp_ref[:nb] - c.pos  # (n_b, 2)
    return jnp.stack([-(w.gravity + z.acc), z.pos, k[:, 0], k[:, 1], c.acc[:, 0], c.acc[:, 1]])


def balance_blocks(cfg, p, c: Trajectory, z: Trajectory, Hz, jac=None):
    """Gauss-Newton Hessian blocks (A, (B_x, B_y), C) of G^b in (U_x, U_y, Theta), shape=(n_b,
    n_b) each.

    G^b is a nonlinear least squares: omega_b ||r||^2 + omega_u ||U||^2 + ||Omega_z dz||^2 with
    r_i = (g + z''_i)(p^r_i - c_i) + z_i c''_i. Its Jacobian blocks are
    dr/dU = -(g + z'') P^pos + z P^acc (the same for both axes) and
    dr_ax/dTheta = (p^r_ax - c_ax) P^acc + c''_ax P^pos (the diagonals ``jac`` of
    :func:`balance_jacobian_diagonals`, formed here when not given).
    """
    w = p.weights
    nb = cfg.n_b
    d = balance_jacobian_diagonals(cfg, p, c, z) if jac is None else jac
    J, K = _jacobians(cfg, d)
    A = 2 * w.omega_b * _dot(J.T, J) + 2 * w.omega_u * jnp.eye(nb, dtype=J.dtype)
    C = Hz
    Bs = []
    for ax in range(2):
        C = C + 2 * w.omega_b * _dot(K[:, ax].T, K[:, ax])
        Bs.append(2 * w.omega_b * _dot(J.T, K[:, ax]))
    return A, tuple(Bs), C


def _jacobians(cfg, d):
    """(J, K) from the diagonals ``d`` (:func:`balance_jacobian_diagonals`): J shape=(n_b,
    n_b); K shape=(n_b, 2, n_b), K[k, ax, j] = (K_ax)_kj."""
    m = condensed_maps(cfg.dt, cfg.n_b)
    Pp, Pa = (jnp.asarray(x, d.dtype) for x in (m.u_pos, m.u_acc))
    J = d[0][:, None] * Pp + d[1][:, None] * Pa
    K = d[2:4].T[:, :, None] * Pa[:, None, :] + d[4:6].T[:, :, None] * Pp[:, None, :]
    return J, K


def slippage_blocks(cfg, p, c: Trajectory, z: Trajectory):
    """Curvature metrics (M_P, M_V) of G^s in Phi (each axis) and V, shape=(n_s, n_s) each."""
    w = p.weights
    ns = cfg.n_s
    Pa = jnp.asarray(condensed_maps(cfg.dt, ns).u_acc, p.c0.dtype)
    k_c, k_z = slippage_curvature(c.acc, z.acc, w.mu, w.gravity)
    M_P = _dot(Pa.T, (w.omega_s * k_c)[:, None] * Pa)
    M_V = _dot(Pa.T, (w.omega_s * k_z)[:, None] * Pa) + 2 * w.omega_v * jnp.eye(ns, dtype=Pa.dtype)
    return M_P, M_V


def balance_schur(cfg, p, c: Trajectory, z: Trajectory, rho, Hz):
    """The balance metric up to its Schur complement: (A^-1, [A^-1 B_x, A^-1 B_y] shape=(n_b,
    2 n_b), the diagonals of B (:func:`balance_jacobian_diagonals`, zero for ``preconditioner
    = "none"``) shape=(6, n_b), S = C - sum B^T A^-1 B shape=(n_b, n_b), C's mean diagonal
    shape=()), with ``rho`` on the coupled entries for ``scheme="admm"``. S is formed as
    :func:`build` forms it (:func:`_balance_parts`: no subtraction); A^-1 B is formed here
    only (the paper's dual step reads its first rows; an iteration applies B matrix-free)."""
    iA, jac, S, dC, s_mean = _balance_parts(cfg, p, c, z, rho, Hz)
    S = S if dC is None else S + jnp.diag(dC)
    return iA, _dot(iA, _coupling_matrix(cfg, p, jac)), jac, S, s_mean


def _coupling_matrix(cfg, p, jac):
    """[B_x, B_y] = 2 omega_b J^T [K_x, K_y], shape=(n_b, 2 n_b) (zero for ``preconditioner =
    "none"``)."""
    nb = cfg.n_b
    if cfg.preconditioner == "none":
        return jnp.zeros((nb, 2 * nb), jac.dtype)
    J, K = _jacobians(cfg, jac)
    return 2 * p.weights.omega_b * _dot(J.T, K.reshape(nb, 2 * nb))


@functools.lru_cache(maxsize=64)
def _split_grams(dt: float, nb: int, n: int) -> np.ndarray:
    """Per part s of the jerks (the first n, coupled, and the rest): P^m_s P^m'_s^T for
    (m, m') = (pos, pos), (pos, acc), (acc, pos), (acc, acc), shape=(2, 4, n_b, n_b)."""
    m = condensed_maps(dt, nb)
    Pp, Pa = np.asarray(m.u_pos, np.float64), np.asarray(m.u_acc, np.float64)
    out = np.stack([
        np.stack([X[:, s] @ Y[:, s].T for X, Y in ((Pp, Pp), (Pp, Pa), (Pa, Pp), (Pa, Pa))])
        for s in (slice(0, n), slice(n, nb))
    ])  # fmt: skip
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=64)
def _row_outer_products(dt: float, nb: int) -> np.ndarray:
    """Per row k of the condensed maps: P^pos_k^T P^pos_k, P^pos_k^T P^acc_k + P^acc_k^T
    P^pos_k, P^acc_k^T P^acc_k, flattened, shape=(3 n_b, n_b^2) (rows (k, term))."""
    m = condensed_maps(dt, nb)
    Pp, Pa = np.asarray(m.u_pos, np.float64), np.asarray(m.u_acc, np.float64)
    pp = Pp[:, :, None] * Pp[:, None, :]
    pa = Pp[:, :, None] * Pa[:, None, :]
    aa = Pa[:, :, None] * Pa[:, None, :]
    out = np.stack([pp, pa + pa.transpose(0, 2, 1), aa], axis=1).reshape(3 * nb, nb * nb)
    out.setflags(write=False)
    return out


def _balance_parts(cfg, p, c: Trajectory, z: Trajectory, rho, Hz):
    """(A^-1, jac, S without its diagonal term, that term dC, S's Tikhonov scale): S = S' +
    diag(dC) is the Schur complement C - sum_ax B_ax^T A^-1 B_ax of the balance metric (dC:
    rho on the coupled entries for ``scheme="admm"``, else None), formed with no subtraction.

    With J' = sqrt(2 omega_b) J, K'_ax = sqrt(2 omega_b) K_ax and A = J'^T J' + D (D diagonal:
    2 omega_u, plus rho on the coupled entries, plus A^-1's Tikhonov term), the Woodbury
    identity I - J' A^-1 J'^T = N^-1, N = I + J' D^-1 J'^T, gives
    S' = H_z + sum_ax K'_ax^T N^-1 K'_ax: a sum of positive semi-definite terms, where
    C - B^T A^-1 B subtracts two nearly equal matrices (float32 against float64 on 64 random
    pushed states: 5.6e-8 of ||S|| in place of 3.8e-6, ``experiments/schur_forms.py``).
    N is formed elementwise: D takes two values (the coupled steps and the rest), so
    J' D^-1 J'^T is the Jacobian's diagonals times constant products of the condensed maps
    (:func:`_split_grams`); N >= I, of condition about 3e3 on those states, is inverted with
    no Tikhonov term. Under ``vmap`` on a GPU the refresh neither forms B nor A^-1 B (the
    compile-only H100 listing, ``experiments/aot_kernels.py``).

    A's and C's traces (the inverses' Tikhonov scales) come from the diagonals and the
    condensed maps' row products (:func:`_frobenius_sq`), not from the formed matrices.
    A's diagonal terms are added inside its inversion (:func:`jaxdmpc.linalg.spd_inverse`'s
    ``diag``: on a GPU the batched kernel forms them).
    """
    dtype = p.c0.dtype
    nb, n = cfg.n_b, cfg.n_couple
    w = p.weights
    couple = jnp.where(jnp.arange(nb) < n, rho, 0.0).astype(dtype)
    admm = cfg.scheme == "admm"
    dC = couple if admm else None
    if cfg.preconditioner == "none":
        eye = jnp.eye(nb, dtype=dtype)
        dA = couple if admm else jnp.zeros((nb,), dtype)
        tr = jnp.asarray(nb, dtype) + (n * rho if admm else 0.0)
        iA = _spd_inverse(eye, mean_diag=tr / nb, diag=dA)
        return iA, jnp.zeros((6, nb), dtype), eye, dC, tr / nb
    jac = balance_jacobian_diagonals(cfg, p, c, z)
    s = jnp.sqrt(2 * w.omega_b)  # K scaled: S is then products alone
    d_u = 2 * w.omega_u
    dA = jnp.full((nb,), d_u, dtype) + (couple if admm else 0.0)
    # the traces of A and C from the diagonals (the jitter's scale, :func:`_frobenius_sq`)
    tr_A = 2 * w.omega_b * _frobenius_sq(cfg.dt, nb, jac[0], jac[1]) + d_u * nb
    tr_K = sum(_frobenius_sq(cfg.dt, nb, jac[4 + ax], jac[2 + ax]) for ax in range(2))
    tr_C = height_tracking_trace(cfg, p) + 2 * w.omega_b * tr_K
    if admm:
        tr_A, tr_C = tr_A + n * rho, tr_C + n * rho
    # J'^T J' = sum_k (rows k of J')^T (rows k of J'), J'_k = a'_k P^pos_k + b'_k P^acc_k: the
    # diagonals' products times constant outer products of the maps' rows (one product of
    # an instance's 3 n_b weights with a constant (3 n_b, n_b^2) matrix: under vmap a GEMM
    # with the batch as rows, where J^T J read a formed J twice)
    a, b = jac[0], jac[1]
    wts = (2 * w.omega_b) * jnp.stack([a * a, a * b, b * b], axis=1).reshape(3 * nb)
    T = jnp.asarray(_row_outer_products(float(cfg.dt), nb), dtype)
    iA = _spd_inverse(_dot(wts, T).reshape(nb, nb), JITTER, mean_diag=tr_A / nb, diag=dA)
    # N = I + J' D^-1 J'^T, D = A's diagonal terms with its Tikhonov term (as inverted above)
    t = JITTER * tr_A / nb
    scale = 2 * w.omega_b / jnp.stack([d_u + (rho if admm else 0.0) + t, d_u + t])
    G = jnp.asarray(_split_grams(float(cfg.dt), nb, n), dtype)  # (2, 4, n_b, n_b)
    # elementwise (one pass writing N under vmap: the maps' products are constants)
    N = jnp.eye(nb, dtype=dtype)
    for m, (u, v) in enumerate(((a, a), (a, b), (b, a), (b, b))):
        N = N + (scale[0] * G[0, m] + scale[1] * G[1, m]) * (u[:, None] * v[None, :])
    iN = _spd_inverse(N, 0.0, mean_diag=jnp.ones((), dtype))
    # S' = H_z + sum_ax K'_ax^T N^-1 K'_ax: N^-1 [K'_x, K'_y], then one product over the
    # rows (k, ax) of both (K stored (k, ax, j))
    K = s * _jacobians(cfg, jac)[1]
    Z = _dot(iN, K.reshape(nb, 2 * nb))
    S = Hz + _dot(K.reshape(2 * nb, nb).T, Z.reshape(2 * nb, nb))
    # S <= C (Loewner): C's mean diagonal bounds S's, 1.0-1.22x of it on 256 random pushed
    # states at their first guess (measured: tr S / tr C from 0.822 to 1)
    return iA, jac, S, dC, tr_C / nb


@functools.lru_cache(maxsize=64)
def _row_products(dt: float, nb: int) -> np.ndarray:
    """Per row k of the condensed maps: (|P^pos_k|^2, P^pos_k . P^acc_k, |P^acc_k|^2)."""
    m = condensed_maps(dt, nb)
    Pp, Pa = np.asarray(m.u_pos, np.float64), np.asarray(m.u_acc, np.float64)
    out = np.stack([(Pp * Pp).sum(1), (Pp * Pa).sum(1), (Pa * Pa).sum(1)])
    out.setflags(write=False)
    return out


def _frobenius_sq(dt, nb, d_pos, d_acc):
    """||diag(d_pos) P^pos + diag(d_acc) P^acc||_F^2 from the diagonals, shape=(): under
    ``vmap`` a few vectors read, where the trace of the formed product reads a whole matrix."""
    r = jnp.asarray(_row_products(float(dt), int(nb)), d_pos.dtype)
    return jnp.sum(d_pos * d_pos * r[0] + 2 * d_pos * d_acc * r[1] + d_acc * d_acc * r[2])


def height_tracking_trace(cfg, p):
    """trace of :func:`height_tracking_hessian`, from the maps' Frobenius norms."""
    m = condensed_maps(cfg.dt, cfg.n_b)
    fro = [float(np.sum(np.asarray(x, np.float64) ** 2)) for x in (m.u_pos, m.u_vel, m.u_acc)]
    w = p.weights
    return sum(2 * w.Omega_z[j] ** 2 * fro[j] for j in range(3))


def build(
    cfg, p, c_b: Trajectory, z_b: Trajectory, c_s: Trajectory, z_s: Trajectory, rho, Hz
) -> Metrics:
    """Metrics at an iterate: previews of (U, Theta) over n_b and (Phi, V) over n_s."""
    dtype = p.c0.dtype
    ns, n = cfg.n_s, cfg.n_couple
    iA, jac, S, dC, s_mean = _balance_parts(cfg, p, c_b, z_b, rho, Hz)
    if cfg.preconditioner == "none":
        M_P, M_V = jnp.eye(ns, dtype=dtype), jnp.eye(ns, dtype=dtype)
    else:
        M_P, M_V = slippage_blocks(cfg, p, c_s, z_s)
    if cfg.scheme == "admm":
        M_P, M_V = M_P + _couple(ns, n, rho, dtype), M_V + _couple(ns, n, rho, dtype)
    # S = S' + diag(dC), its diagonal term added inside the inversion
    iS = spd_inverse_guarded(S, mean_diag=s_mean, diag=dC)
    iP, iV = _spd_inverse(M_P), _spd_inverse(M_V)
    if cfg.scheme == "admm":
        S_phi = S_theta = jnp.zeros((n, n), dtype)
    else:
        # n x n blocks of the inverse metrics: the dual step is their harmonic sum's inverse.
        nb = cfg.n_b
        AiB = _dot(iA, _coupling_matrix(cfg, p, jac))
        Ab = [AiB[:n, ax * nb : (ax + 1) * nb] for ax in range(2)]
        iU = sum(iA[:n, :n] + _dot(Ab[ax], _dot(iS, Ab[ax].T)) for ax in range(2))
        iU = 0.5 * iU
        S_phi = _spd_inverse(iU + iP[:n, :n])
        S_theta = spd_inverse_guarded(iS[:n, :n] + iV[:n, :n])
    return Metrics(iA, jac, iS, iP, iV, S_phi, S_theta)


def in_acceleration_coordinates(K, dt):
    """dt^2 T K T^T: an inverse metric on jerks carried to acceleration coordinates."""
    return (dt * dt) * jnp.cumsum(jnp.cumsum(K, axis=0), axis=1)


def _sweep_active(K, b, active):
    """Sweep the pivots of K in ``active`` (one after another, Goodnight 1979), carrying b.

    Returns (b', swept): on the swept indices b' = K_II^-1 b_I, elsewhere b_F - K_FI K_II^-1 b_I.
    A pivot that has fallen below PIVOT_FLOOR of K's largest diagonal (float32 rounding on an
    ill-conditioned K) is not swept, and its index is left free.
    """
    floor = PIVOT_FLOOR * jnp.max(jnp.diag(K))

    def body(c):
        K, b, left, swept = c
        k = jnp.argmax(left)
        p = K[k, k]
        ok = p > floor
        p = jnp.where(ok, p, 1.0)
        col, bk = K[:, k], b[k]
        Kn = sweep_pivot(K, k, p)
        bn = (b - col * bk / p).at[k].set(bk / p)
        K, b = jnp.where(ok, Kn, K), jnp.where(ok, bn, b)
        return K, b, left.at[k].set(False), swept.at[k].set(ok)

    _, b, _, swept = jax.lax.while_loop(
        lambda c: jnp.any(c[2]), body, (K, b, active, jnp.zeros_like(active))
    )
    return b, swept


def two_metric(K, z_acc0, v, gv, dh, dv, dt, lower_bound, couple=None):
    """The two-metric projection's direction (see the module note).

    Args:
      K: shape=(m, m), the inverse metric of v in jerks (``iS``, ``iV``); carried to
        acceleration coordinates (:func:`in_acceleration_coordinates`) only where (2) binds.
      z_acc0: the measured z''. v, gv, dv: shape=(m,), the jerks, the gradient in them and the
        metric's direction; dh: the metric's direction in the other variables of the step.
      dt: period. lower_bound: the bound of (2) on z''.
      couple: ``couple(dh, zI) -> dh``, for a metric that couples v with the other variables:
        their correction -K_{h, I} zI, with zI = K_II^-1 d0_I in acceleration coordinates
        (zeros off the active set). None: the metric is block diagonal, dh is kept.

    Returns:
      (dh', dv'). Where no acceleration is bound-active (under ``vmap``: in no instance of the
      batch), the correction is skipped: it runs in a ``lax.while_loop`` of at most one
      iteration, entered only then.
    """
    dtype = v.dtype
    y = vertical_accelerations(z_acc0, v, dt)
    gy = (gv - jnp.concatenate([gv[1:], jnp.zeros((1,), dtype)])) / dt  # (dt T)^-T gv
    active = (y <= lower_bound + EPS_ACTIVE) & (gy > 0)

    def correct(c):
        dh, dv, _ = c
        Ky = in_acceleration_coordinates(K, dt)
        b, swept = _sweep_active(Ky, dt * jnp.cumsum(dv), active)
        # the active ones' scaled gradient step, stopped at the bound: at alpha = 1 the
        # unprojected direction then meets (2) on I (a step limit taken along it, the
        # friction cone's, is not shortened by a move the projector would undo)
        dy = jnp.where(swept, jnp.maximum(-jnp.diag(Ky) * gy, lower_bound - y), b)
        dv = jerks_from_accelerations(jnp.zeros((), dtype), dy, dt)
        if couple is not None:
            dh = couple(dh, jnp.where(swept, b, 0.0))
        return dh, dv, jnp.asarray(False)

    dh, dv, _ = jax.lax.while_loop(lambda c: c[2], correct, (dh, dv, jnp.any(active)))
    return dh, dv


def _from_acc(zI, dt):
    """dt T^T zI: an acceleration-coordinate multiplier carried back to jerks."""
    return dt * jnp.cumsum(zI[::-1])[::-1]


def balance_two_metric(m: Metrics, dU, dT, z_acc0, T, gT, dt, lower_bound, omega_b):
    """:func:`two_metric` on Theta, the horizontal jerks corrected through the coupling
    (A^-1 B applied as A^-1 (B v), B matrix-free: :func:`coupling`)."""

    def couple(dU, zI):
        dTh = _dot(m.iS, _from_acc(zI, dt))  # K_{Theta, I} zI in jerks
        return dU + _dot(m.iA, coupling(m, dTh, dt, omega_b))

    return two_metric(m.iS, z_acc0, T, gT, dU, dT, dt, lower_bound, couple)


def slippage_two_metric(m: Metrics, dP, dV, z_acc0, V, gV, dt, lower_bound):
    """:func:`two_metric` on V (the slippage metric does not couple Phi with V)."""
    return two_metric(m.iV, z_acc0, V, gV, dP, dV, dt, lower_bound)


@functools.lru_cache(maxsize=64)
def _coupling_maps(dt: float, nb: int) -> tuple[np.ndarray, np.ndarray]:
    """[P^pos^T, P^acc^T], shape=(n_b, 2 n_b), and [P^acc; P^pos], shape=(2 n_b, n_b)."""
    m = condensed_maps(dt, nb)
    out = np.concatenate([m.u_pos.T, m.u_acc.T], axis=1), np.concatenate([m.u_acc, m.u_pos])
    for x in out:
        x.setflags(write=False)
    return out


def coupling_transpose(m: Metrics, a: jnp.ndarray, dt: float, omega_b) -> jnp.ndarray:
    """sum_ax B_ax^T a_ax, shape=(n_b,), from B_ax = 2 omega_b J^T K_ax without B.

    ``a`` shape=(n_b, 2). J a_ax = diag(d_a) P^pos a_ax + diag(d_b) P^acc a_ax and K_ax^T w =
    P^acc^T (k_ax w) + P^pos^T (e_ax w): two products with constant maps (shared by the
    batch: under ``vmap`` an instance reads and writes vectors only) and elementwise work.
    The products are written vector-first (a^T [P^pos^T, P^acc^T]) so that the batch stays
    the leading dimension of their results (a constant-first product under ``vmap`` gives the
    batch as the minor dimension, and XLA transposes it back).
    """
    nb = a.shape[0]
    PT, PS = (jnp.asarray(x, a.dtype) for x in _coupling_maps(float(dt), int(nb)))
    d = m.jac
    u = _dot(a.T, PT)  # (2, 2 n_b): per axis [P^pos a_ax, P^acc a_ax]
    w = 2 * omega_b * (d[0][None] * u[:, :nb] + d[1][None] * u[:, nb:])  # 2 omega_b J a_ax
    s = jnp.concatenate([d[2] * w[0] + d[3] * w[1], d[4] * w[0] + d[5] * w[1]])
    return _dot(s, PS)


def coupling(m: Metrics, v: jnp.ndarray, dt: float, omega_b) -> jnp.ndarray:
    """(B_x v, B_y v), shape=(n_b, 2), from B_ax = 2 omega_b J^T K_ax without B (as
    :func:`coupling_transpose`): K_ax v = diag(k_ax) P^acc v + diag(e_ax) P^pos v, then
    J^T w = P^pos^T (d_a w) + P^acc^T (d_b w); products with the constant maps, vector-first
    (the batch stays the leading dimension)."""
    nb = v.shape[0]
    PT, PS = (jnp.asarray(x, v.dtype) for x in _coupling_maps(float(dt), int(nb)))
    d = m.jac
    u = _dot(v, PT)  # (2 n_b,): [P^pos v, P^acc v]
    k = jnp.stack([d[2] * u[nb:] + d[4] * u[:nb], d[3] * u[nb:] + d[5] * u[:nb]])  # K_ax v
    w = 2 * omega_b * k  # (2, n_b)
    # J^T w_ax = [d_b w; d_a w] . [P^acc; P^pos] (PS's rows; two products summed instead
    # gave the iteration 2.9 KB more, the H100 listing)
    return _dot(jnp.concatenate([d[1][None] * w, d[0][None] * w], axis=1), PS).T


def balance_direction(m: Metrics, gU: jnp.ndarray, gT: jnp.ndarray, dt: float, omega_b):
    """-M_b^-1 (gU, gT) by block elimination; gU shape=(n_b, 2), gT shape=(n_b,); ``dt`` (s,
    static) and ``omega_b`` give B from the metric's diagonals (:func:`coupling_transpose`,
    :func:`coupling`). The last step applies A^-1 to B dT (A^-1 read again, 6.4 KB a float32
    instance under vmap) rather than the stored A^-1 B (12.8 KB)."""
    a = _dot(m.iA, gU)  # (n_b, 2): A^-1 g_x, A^-1 g_y
    rhs = gT - coupling_transpose(m, a, dt, omega_b)
    dT = _dot(m.iS, rhs)
    dU = a - _dot(m.iA, coupling(m, dT, dt, omega_b))
    return -dU, -dT


def slippage_direction(m: Metrics, gP: jnp.ndarray, gV: jnp.ndarray):
    """-M_s^-1 (gP, gV); gP shape=(n_s, 2), gV shape=(n_s,)."""
    return -_dot(m.iP, gP), -_dot(m.iV, gV)
