r"""ZMP preview control (Kajita et al. 2003) on the cart-table model, gains after Katayama 1985.

Cart-table model. Per horizontal axis the CoM ``c`` (m) at constant height ``z_c`` (m) is a
triple integrator driven by its jerk ``u`` (m/s^3), and the ZMP ``p`` (m) is its output:

.. math::

    x_{k+1} = A x_k + B u_k,\qquad p_k = C x_k,\qquad
    x = (c, \dot c, \ddot c),\quad C = \begin{bmatrix}1 & 0 & -z_c/g\end{bmatrix},   \tag{Z1}

with ``A, B`` the exact constant-jerk discretisation of :func:`jaxdmpc.preview.integrator`
and ``g`` in m/s^2. The controller minimises, for the ZMP error :math:`e_i = p_i - p^{ref}_i`,

.. math::

    J = \sum_{i=k}^{\infty} Q_e e_i^2 + \Delta x_i^\top Q_x \Delta x_i + R\,\Delta u_i^2,
    \qquad \Delta x_i = x_i - x_{i-1},\ \Delta u_i = u_i - u_{i-1}.                 \tag{Z2}

Augmented system (Katayama et al. 1985). With :math:`\tilde x = (e, \Delta x)` (4 states),

.. math::

    \tilde x_{k+1} = \tilde A \tilde x_k + \tilde B \Delta u_k - \tilde I\,\Delta p^{ref}_{k+1},
    \quad \tilde A = \begin{bmatrix}1 & CA\\ 0 & A\end{bmatrix},\
    \tilde B = \begin{bmatrix}CB\\ B\end{bmatrix},\
    \tilde I = \begin{bmatrix}1\\ 0\end{bmatrix},\
    \tilde Q = \begin{bmatrix}Q_e & 0\\ 0 & Q_x\end{bmatrix},                          \tag{Z3}

and :math:`\tilde P` the stabilising solution of the discrete algebraic Riccati equation

.. math::

    \tilde P = \tilde A^\top \tilde P \tilde A - \tilde A^\top \tilde P \tilde B\,
    S^{-1} \tilde B^\top \tilde P \tilde A + \tilde Q,\qquad
    S = R + \tilde B^\top \tilde P \tilde B.                                          \tag{Z4}

Gains. :math:`[G_i,\ G_x] = S^{-1} \tilde B^\top \tilde P \tilde A`, the closed loop
:math:`\tilde A_c = \tilde A - \tilde B [G_i, G_x]`, and the preview gains

.. math::

    G_d(j) = S^{-1} \tilde B^\top X_{j-1},\quad X_0 = -\tilde P \tilde I,\quad
    X_j = \tilde A_c^\top X_{j-1},\qquad j = 1 \dots N_L,                             \tag{Z5}

so :math:`G_d(1) = -G_i`. The optimal increment is
:math:`\Delta u_k = -G_i e_k - G_x \Delta x_k - \sum_j G_d(j) \Delta p^{ref}_{k+j}` (the
reference is taken constant after :math:`N_L` samples); summed over time it is Kajita's law

.. math::

    u_k = -G_i \sum_{i=0}^{k} e_i - G_x x_k - \sum_{j=1}^{N_L} G_d(j)\, p^{ref}_{k+j}.  \tag{Z6}

Start. Summing the increments from a previous input :math:`u_{-1}` and state :math:`x_{-1}`
gives (Z6) with an initial error sum :math:`E` iff
:math:`u_{-1} + G_x x_{-1} + \sum_j G_d(j) p^{ref}_{j-1} = -G_i E`. Starting at rest
(:math:`x_{-1} = x_0`, :math:`u_{-1} = 0`) that fixes

.. math::

    E = -\bigl(G_x x_0 + \textstyle\sum_{j=1}^{N_L} G_d(j)\, p^{ref}_{j-1}\bigr) / G_i,   \tag{Z7}

the optional bumpless start of :func:`init`. The default (zero sum, as in the paper) acts as
if the jerk before the start had been :math:`-(G_x x_0 + \sum_j G_d(j) p^{ref}_{j-1})`: a kick
whenever the first window already holds a moving reference.

(Z4) is solved offline in numpy float64 by the structure-preserving doubling algorithm
(quadratic convergence; no SciPy), and its relative residual is kept with the gains. The
controller (Z6) is pure JAX for one robot: both axes share the gains and are the two columns
of the state; batch with ``jax.vmap``. The gains are constants (not traced): a
:class:`ZMPPreviewGains` hashes by identity, so it may be a static argument of ``jax.jit``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from numbers import Integral
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdmpc.errors import ConfigError, SolverError, StateError, check_real
from jaxdmpc.preview import integrator
from jaxdmpc.problem import _concrete

DARE_TOL = 1e-12
"""Relative change of the doubling iterate at which (Z4) is taken as solved."""
DARE_MAX_RESIDUAL = 1e-9
"""Largest accepted relative residual of (Z4), ||F(P) - P||_F / ||P||_F."""
_HI = "highest"  # TF32 on GPUs would cost ~1e-3 relative error in gains of size ~1e4.


def _riccati_rhs(A, B, Q, R, P):
    S = R + B.T @ P @ B
    return A.T @ P @ A - A.T @ P @ B @ np.linalg.solve(S, B.T @ P @ A) + Q


def dare_residual(A, B, Q, R, P) -> float:
    """Relative residual of (Z4): ``||rhs(P) - P||_F / ||P||_F``."""
    P = np.asarray(P, np.float64)
    rhs = _riccati_rhs(A, B, Q, R, P)
    return float(np.linalg.norm(rhs - P) / max(np.linalg.norm(P), np.finfo(float).tiny))


def solve_dare(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, *, max_iter: int = 64
) -> tuple[np.ndarray, float]:
    """Stabilising solution of (Z4) by structure-preserving doubling, numpy float64.

    Iterates (Chu, Fan & Lin 2005) ``A' = A W^-1 A``, ``G' = G + A W^-1 G A^T``,
    ``H' = H + A^T H W^-1 A`` with ``W = I + G H``, from ``G = B R^-1 B^T``, ``H = Q``;
    ``H`` converges quadratically to ``P`` for stabilisable ``(A, B)`` and detectable
    ``(A, Q^1/2)``.

    Returns:
      ``(P, residual)``: shape=(n, n) symmetric solution and its relative residual.

    Raises:
      SolverError: no convergence in ``max_iter`` doublings or residual above
        ``DARE_MAX_RESIDUAL``.
    """
    A = np.asarray(A, np.float64)
    B = np.asarray(B, np.float64).reshape(A.shape[0], -1)
    Q = np.asarray(Q, np.float64)
    R = np.atleast_2d(np.asarray(R, np.float64))
    n = A.shape[0]
    Ak, Gk, Hk = A.copy(), B @ np.linalg.solve(R, B.T), Q.copy()
    for _ in range(max_iter):
        W = np.eye(n) + Gk @ Hk
        WiA = np.linalg.solve(W, Ak)
        WiG = np.linalg.solve(W, Gk)
        H_next = Hk + Ak.T @ Hk @ WiA
        Gk = Gk + Ak @ WiG @ Ak.T
        Ak = Ak @ WiA
        Gk, H_next = 0.5 * (Gk + Gk.T), 0.5 * (H_next + H_next.T)
        change = np.linalg.norm(H_next - Hk) / max(np.linalg.norm(H_next), 1e-300)
        Hk = H_next
        if change <= DARE_TOL:
            break
    else:
        raise SolverError(f"DARE doubling did not converge in {max_iter} iterations")
    res = dare_residual(A, B, Q, R, Hk)
    if not res <= DARE_MAX_RESIDUAL:
        raise SolverError(f"DARE residual {res:.3e} above DARE_MAX_RESIDUAL")
    return Hk, res


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ZMPPreviewGains:
    """Gains of (Z6) and the model they were designed for (numpy float64, read-only).

    Attributes:
      dt: sampling period, s.
      z_c: CoM height, m.
      g: gravity, m/s^2.
      n_preview: preview length N_L in samples (static).
      q_e, r: weights of (Z2); q_x: shape=(3, 3).
      A: shape=(3, 3); B: shape=(3,); C: shape=(3,), model (Z1).
      p_dare: shape=(4, 4), solution of (Z4); dare_residual: its relative residual.
      g_i: integral gain (float); g_x: shape=(3,), state gain; g_d: shape=(N_L,), G_d(1..N_L).
    """

    dt: float
    z_c: float
    g: float
    n_preview: int
    q_e: float
    r: float
    q_x: np.ndarray = field(repr=False)
    A: np.ndarray = field(repr=False)
    B: np.ndarray = field(repr=False)
    C: np.ndarray = field(repr=False)
    p_dare: np.ndarray = field(repr=False)
    dare_residual: float
    g_i: float
    g_x: np.ndarray = field(repr=False)
    g_d: np.ndarray = field(repr=False)


def _positive(name: str, value) -> float:
    return check_real(f"zmp_preview.{name}", value, 0.0)


def augmented_system(
    dt: float, z_c: float, g: float = 9.81
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A~, B~, C)`` of (Z3): shapes (4, 4), (4,), (3,)."""
    A, B = integrator(dt)
    C = np.array([1.0, 0.0, -z_c / g])
    At = np.zeros((4, 4))
    At[0, 0], At[0, 1:], At[1:, 1:] = 1.0, C @ A, A
    Bt = np.concatenate([[C @ B], B])
    return At, Bt, C


def check_gains(gains: ZMPPreviewGains, dt, z_c, g, prefix: str = "zmp_gains") -> None:
    """ConfigError unless ``gains`` were designed for the loop they drive: its period ``dt``
    (s), CoM height ``z_c`` (m) and gravity ``g``, each compared where concrete (a sweep may
    trace the height or gravity). Gains of another period are no error the loop would see:
    designed at dt 10 ms and run every 25 ms, the reduced model's walk grew a CoP error of
    1e20 mm with every value finite (review, 2026-12-21)."""
    for name, designed, actual in zip(("dt", "z_c", "g"), (gains.dt, gains.z_c, gains.g),
                                      (dt, z_c, g), strict=True):  # fmt: skip
        a = _concrete(actual)
        if a is not None and a.shape == () and not np.isclose(designed, float(a), rtol=1e-6):
            raise ConfigError(
                f"{prefix}.{name}", designed,
                f"the loop's {float(a):g} (zmp_preview.design for its period, CoM height and "
                "gravity)",
            )  # fmt: skip


def design(
    dt: float,
    z_c: float,
    n_preview: int,
    q_e: float = 1.0,
    r: float = 1e-6,
    g: float = 9.81,
    q_x: np.ndarray | None = None,
) -> ZMPPreviewGains:
    """Solve (Z4) and build the gains (Z5) for sampling ``dt`` (s) and CoM height ``z_c`` (m).

    Raises:
      ConfigError: a non-positive ``dt``, ``z_c``, ``q_e``, ``r``, ``g``, ``n_preview < 1``,
        or ``q_x`` not a symmetric positive semi-definite 3x3 matrix; named
        ``"zmp_preview.<arg>"``.
      SolverError: (Z4) could not be solved to ``DARE_MAX_RESIDUAL``.
    """
    dt, z_c, q_e, r, g = (
        _positive(k, v) for k, v in (("dt", dt), ("z_c", z_c), ("q_e", q_e), ("r", r), ("g", g))
    )
    if not (isinstance(n_preview, Integral) and not isinstance(n_preview, bool)):
        raise ConfigError("zmp_preview.n_preview", n_preview, "an integer >= 1")
    if n_preview < 1:
        raise ConfigError("zmp_preview.n_preview", n_preview, "an integer >= 1")
    qx = np.zeros((3, 3)) if q_x is None else np.asarray(q_x, np.float64)
    if (
        qx.shape != (3, 3)
        or not np.all(np.isfinite(qx))
        or not np.allclose(qx, qx.T)
        or np.linalg.eigvalsh(0.5 * (qx + qx.T)).min() < -1e-12 * max(1.0, np.abs(qx).max())
    ):
        raise ConfigError("zmp_preview.q_x", q_x, "a symmetric positive semi-definite 3x3")
    At, Bt, C = augmented_system(dt, z_c, g)
    A, B = integrator(dt)
    Qt = np.zeros((4, 4))
    Qt[0, 0], Qt[1:, 1:] = q_e, 0.5 * (qx + qx.T)
    P, res = solve_dare(At, Bt[:, None], Qt, np.array([[r]]))
    S = r + Bt @ P @ Bt
    K = (Bt @ P @ At) / S  # (4,): [G_i, G_x]
    Ac = At - np.outer(Bt, K)
    g_d = np.empty(n_preview)
    X = -P[:, 0]  # X_0 = -P~ I~
    for j in range(n_preview):
        g_d[j] = (Bt @ X) / S
        X = Ac.T @ X
    return ZMPPreviewGains(
        dt=dt,
        z_c=z_c,
        g=g,
        n_preview=int(n_preview),
        q_e=q_e,
        r=r,
        q_x=_frozen(qx),
        A=_frozen(A),
        B=_frozen(B),
        C=_frozen(C),
        p_dare=_frozen(P),
        dare_residual=res,
        g_i=float(K[0]),
        g_x=_frozen(K[1:]),
        g_d=_frozen(g_d),
    )


class ZMPPreviewState(NamedTuple):
    """State of (Z6) for one robot.

    Attributes:
      x: shape=(3, 2), float; CoM (position m, velocity m/s, acceleration m/s^2), columns x, y.
      e_sum: shape=(2,), same dtype; running sum of ZMP errors, m.
    """

    x: jnp.ndarray
    e_sum: jnp.ndarray


class ZMPPreviewRollout(NamedTuple):
    """Closed-loop run of (Z6) over T samples.

    Attributes:
      com: shape=(T, 3, 2), CoM state x_k, k = 0..T-1.
      jerk: shape=(T, 2), input u_k, m/s^3.
      zmp: shape=(T, 2), ZMP p_k = C x_k, m.
      final: the state after the last step (x_T).
    """

    com: jnp.ndarray
    jerk: jnp.ndarray
    zmp: jnp.ndarray
    final: ZMPPreviewState


def init(
    c0_state: jnp.ndarray,
    gains: ZMPPreviewGains | None = None,
    zmp_ref_window: jnp.ndarray | None = None,
) -> ZMPPreviewState:
    """Start (Z6) from a CoM state shape=(3, 2), or positions shape=(2,) at rest.

    With ``gains`` and the first window (shape=(N_L + 1, 2), as for :func:`step`) the start
    is bumpless (Z7): ``e_sum`` is set so that (Z6) would have given ``u = 0`` one sample
    earlier, so the first input equals the optimal increment of (Z2) from rest. Without them
    ``e_sum = 0`` (Kajita's law as written), which kicks the CoM when the first window
    already holds a moving reference.
    """
    x = jnp.asarray(c0_state)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    if x.shape == (2,):
        x = jnp.concatenate([x[None, :], jnp.zeros((2, 2), x.dtype)], axis=0)
    if x.shape != (3, 2):
        raise StateError("zmp_preview.c0_state", x.shape, "shape (3, 2) or (2,)")
    if (gains is None) != (zmp_ref_window is None):
        raise StateError("zmp_preview.init", "one of gains/zmp_ref_window", "both or neither")
    if gains is None:
        return ZMPPreviewState(x=x, e_sum=jnp.zeros((2,), x.dtype))
    ref = _window(gains, zmp_ref_window, x.dtype)
    g_x, g_d = jnp.asarray(gains.g_x, x.dtype), jnp.asarray(gains.g_d, x.dtype)
    offset = jnp.matmul(g_x, x, precision=_HI) + jnp.matmul(g_d, ref[:-1], precision=_HI)
    return ZMPPreviewState(x=x, e_sum=-offset / jnp.asarray(gains.g_i, x.dtype))


def _window(gains: ZMPPreviewGains, zmp_ref_window, dtype) -> jnp.ndarray:
    n_l = gains.n_preview
    ref = jnp.asarray(zmp_ref_window, dtype)
    if ref.shape != (n_l + 1, 2):
        raise StateError("zmp_preview.zmp_ref_window", ref.shape, f"shape ({n_l + 1}, 2)")
    return ref


def step(
    gains: ZMPPreviewGains, state: ZMPPreviewState, zmp_ref_window: jnp.ndarray
) -> tuple[ZMPPreviewState, jnp.ndarray, jnp.ndarray]:
    """One sample of (Z6).

    Args:
      gains: from :func:`design` (constants).
      state: current state; its dtype is kept.
      zmp_ref_window: shape=(N_L + 1, 2), row 0 the current reference p^ref_k, row j the
        reference j samples ahead (see :func:`jaxdmpc.gait.preview_window`).

    Returns:
      ``(next_state, u, zmp)``: u shape=(2,) the jerk applied at k; zmp shape=(2,) the ZMP
      p_k = C x_k of the current state, the one compared with row 0.
    """
    x = state.x
    dt_ = x.dtype
    ref = _window(gains, zmp_ref_window, dt_)
    A, B, C = (jnp.asarray(m, dt_) for m in (gains.A, gains.B, gains.C))
    g_x, g_d = jnp.asarray(gains.g_x, dt_), jnp.asarray(gains.g_d, dt_)
    zmp = jnp.matmul(C, x, precision=_HI)
    e_sum = state.e_sum + (zmp - ref[0])
    u = (
        -jnp.asarray(gains.g_i, dt_) * e_sum
        - jnp.matmul(g_x, x, precision=_HI)
        - jnp.matmul(g_d, ref[1:], precision=_HI)
    )
    x_next = jnp.matmul(A, x, precision=_HI) + B[:, None] * u[None, :]
    return ZMPPreviewState(x=x_next, e_sum=e_sum), u, zmp


def track(
    gains: ZMPPreviewGains, x0: jnp.ndarray, zmp_ref: jnp.ndarray, bumpless: bool = False
) -> ZMPPreviewRollout:
    """Run (Z6) for T = len(zmp_ref) - N_L samples in ``lax.scan``.

    Args:
      gains: from :func:`design`.
      x0: initial CoM state, shape=(3, 2) or (2,) (see :func:`init`); sets the dtype.
      zmp_ref: shape=(T + N_L, 2), the reference (hold its last value to extend it).
      bumpless: (static) start with the bumpless ``e_sum`` of (Z7) instead of 0.
    """
    n_l = gains.n_preview
    ref = jnp.asarray(zmp_ref)
    if ref.ndim != 2 or ref.shape[1] != 2 or ref.shape[0] < n_l + 1:
        raise StateError("zmp_preview.zmp_ref", ref.shape, f"shape (T + {n_l}, 2), T >= 1")
    state0 = init(x0)
    ref = ref.astype(state0.x.dtype)
    if bumpless:
        state0 = init(state0.x, gains, ref[: n_l + 1])
    n_t = ref.shape[0] - n_l

    def body(state, k):
        window = jax.lax.dynamic_slice(ref, (k, 0), (n_l + 1, 2))
        nxt, u, zmp = step(gains, state, window)
        return nxt, (state.x, u, zmp)

    final, (com, jerk, zmp) = jax.lax.scan(body, state0, jnp.arange(n_t))
    return ZMPPreviewRollout(com=com, jerk=jerk, zmp=zmp, final=final)
