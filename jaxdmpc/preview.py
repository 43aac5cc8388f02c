r"""Jerk-driven preview models (section III.B of the paper).

Each controlled quantity -- CoM horizontal position ``c`` (x, y), CoM height ``z`` and torso
angles ``a`` (about x, y) -- is a triple integrator whose input is its jerk (``u``, ``v``,
``w``). With a constant jerk over one period ``dt`` the exact discretisation is

.. math::

    \hat x_{k+i+1|k} = A \hat x_{k+i|k} + B u_{k+i|k},\quad
    A = \begin{bmatrix}1 & dt & dt^2/2\\ 0 & 1 & dt\\ 0 & 0 & 1\end{bmatrix},\quad
    B = \begin{bmatrix}dt^3/6\\ dt^2/2\\ dt\end{bmatrix},

with state :math:`\hat x = (x, \dot x, \ddot x)`. Stacking the preview steps
:math:`i = 1 \dots n` gives the condensed maps used by every cost,

.. math::

    X^{pos} = P^{pos}_x \hat x_k + P^{pos}_u U,\quad\text{and likewise for vel, acc,}

where :math:`P_u` are lower-triangular Toeplitz. Two evaluations are offered, equal to
rounding: ``"dense"`` multiplies by the precomputed maps stacked into one matrix; ``"cumsum"``
runs the recurrence as three nested cumulative sums (O(n) work, no matrix). ``jaxdmpc bench solver``
times both; see ``BENCHMARKS.md`` for which is faster where.

Units: positions in m (or rad for the torso), velocities per s, accelerations per s^2,
jerks per s^3, ``dt`` in s.
"""

from __future__ import annotations

import functools
from typing import Literal, NamedTuple

import jax.numpy as jnp
import numpy as np

PreviewMethod = Literal["dense", "cumsum"]


class Trajectory(NamedTuple):
    """Previewed states at steps 1..n.

    Attributes:
      pos: shape=(n, *axes), previewed position.
      vel: shape=(n, *axes), previewed velocity.
      acc: shape=(n, *axes), previewed acceleration.
    """

    pos: jnp.ndarray
    vel: jnp.ndarray
    acc: jnp.ndarray


class CondensedMaps(NamedTuple):
    """Condensed preview maps over n steps (float64 numpy arrays).

    Attributes:
      x_pos, x_vel, x_acc: shape=(n, 3), effect of the measured state (pos, vel, acc).
      u_pos, u_vel, u_acc: shape=(n, n), effect of the jerks; lower triangular Toeplitz.
    """

    x_pos: np.ndarray
    x_vel: np.ndarray
    x_acc: np.ndarray
    u_pos: np.ndarray
    u_vel: np.ndarray
    u_acc: np.ndarray


def integrator(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(A, B)`` of the exact constant-jerk discretisation (section III.B)."""
    A = np.array([[1.0, dt, dt * dt / 2.0], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    B = np.array([dt**3 / 6.0, dt * dt / 2.0, dt])
    return A, B


@functools.lru_cache(maxsize=64)
def condensed_maps(dt: float, n: int) -> CondensedMaps:
    """Condensed maps from (measured state, jerk horizon) to previewed pos/vel/acc, steps 1..n."""
    A, B = integrator(dt)
    Px = np.zeros((n, 3, 3))
    Pu = np.zeros((n, 3, n))
    Ai = np.eye(3)
    for i in range(n):
        Ai = A @ Ai  # A^(i+1)
        Px[i] = Ai
    # Effect of jerk j on step i (1-based i = row + 1): A^(i-1-j) B for j < i.
    AkB = [B]
    for _ in range(n - 1):
        AkB.append(A @ AkB[-1])
    for i in range(n):
        for j in range(i + 1):
            Pu[i, :, j] = AkB[i - j]
    for m in (Px, Pu):
        m.setflags(write=False)
    return CondensedMaps(Px[:, 0], Px[:, 1], Px[:, 2], Pu[:, 0], Pu[:, 1], Pu[:, 2])


def _preview_cumsum(x0: jnp.ndarray, jerks: jnp.ndarray, dt: float) -> Trajectory:
    p0, v0, a0 = x0[0], x0[1], x0[2]
    dtype = jerks.dtype
    dt = jnp.asarray(dt, dtype)
    acc = a0[None] + dt * jnp.cumsum(jerks, axis=0)
    acc_prev = jnp.concatenate([a0[None], acc[:-1]], axis=0)
    vel = v0[None] + jnp.cumsum(dt * acc_prev + (dt * dt / 2) * jerks, axis=0)
    vel_prev = jnp.concatenate([v0[None], vel[:-1]], axis=0)
    pos = p0[None] + jnp.cumsum(
        dt * vel_prev + (dt * dt / 2) * acc_prev + (dt**3 / 6) * jerks, axis=0
    )
    return Trajectory(pos, vel, acc)


@functools.lru_cache(maxsize=64)
def stacked_map(dt: float, n: int) -> np.ndarray:
    """[[X^pos, P^pos], [X^vel, P^vel], [X^acc, P^acc]], shape=(3 n, 3 + n): one product gives
    every previewed quantity of :func:`preview` (one matrix multiply in place of six)."""
    m = condensed_maps(dt, n)
    M = np.block([[m.x_pos, m.u_pos], [m.x_vel, m.u_vel], [m.x_acc, m.u_acc]])
    M.setflags(write=False)
    return M


def _preview_dense(x0: jnp.ndarray, jerks: jnp.ndarray, dt: float) -> Trajectory:
    n = jerks.shape[0]
    M = jnp.asarray(stacked_map(float(dt), int(n)), jerks.dtype)
    # TF32 on GPUs would cost ~1e-3 relative error in the maps: full precision.
    X = jnp.concatenate([x0, jerks], axis=0)
    out = jnp.dot(X.T, M.T, precision="highest").T
    return Trajectory(out[:n], out[n : 2 * n], out[2 * n :])


def preview(
    x0: jnp.ndarray, jerks: jnp.ndarray, dt: float, method: PreviewMethod = "cumsum"
) -> Trajectory:
    """Preview the triple integrator from measured state ``x0`` under ``jerks``.

    Args:
      x0: shape=(3, *axes), measured (position, velocity, acceleration).
      jerks: shape=(n, *axes), jerk at steps 0..n-1.
      dt: sampling period in s (static).
      method: ``"cumsum"`` (O(n)) or ``"dense"`` (condensed matrices).

    Returns:
      The previewed :class:`Trajectory` at steps 1..n.
    """
    x0 = jnp.asarray(x0, jerks.dtype)
    if method == "cumsum":
        return _preview_cumsum(x0, jerks, dt)
    if method == "dense":
        return _preview_dense(x0, jerks, dt)
    raise ValueError(f"preview method = {method!r} is invalid: use 'dense' or 'cumsum'")


def preview_many(
    pairs: tuple[tuple[jnp.ndarray, jnp.ndarray], ...], dt: float, method: PreviewMethod = "cumsum"
) -> tuple[Trajectory, ...]:
    """:func:`preview` of several (x0, jerks) pairs over the same n steps in one evaluation.

    The columns are stacked (CoM x, y and height, say), previewed together -- one matrix
    product for ``"dense"`` -- and split again; equal to separate calls.

    Args:
      pairs: ``(x0, jerks)`` with x0 shape=(3,) or (3, k), jerks shape=(n,) or (n, k).
      dt: sampling period in s (static). method: as in :func:`preview`.
    """
    dtype = jnp.result_type(*(j for _, j in pairs))
    cols = [(jnp.asarray(x0, dtype), jnp.asarray(j, dtype)) for x0, j in pairs]
    flat = [(x0.reshape(3, -1), j.reshape(j.shape[0], -1)) for x0, j in cols]
    t = preview(
        jnp.concatenate([x for x, _ in flat], axis=1),
        jnp.concatenate([j for _, j in flat], axis=1),
        dt,
        method,
    )
    out, start = [], 0
    for (_, j), (_, jf) in zip(cols, flat, strict=True):
        k = jf.shape[1]
        out.append(
            Trajectory(*(q[:, start : start + k].reshape(j.shape) for q in (t.pos, t.vel, t.acc)))
        )
        start += k
    return tuple(out)


def jerks_from_accelerations(a0: jnp.ndarray, acc: jnp.ndarray, dt: float) -> jnp.ndarray:
    """Inverse of the acceleration part of the preview: jerks that give ``acc`` at steps 1..n."""
    acc_prev = jnp.concatenate([jnp.asarray(a0, acc.dtype)[None], acc[:-1]], axis=0)
    return (acc - acc_prev) / jnp.asarray(dt, acc.dtype)
