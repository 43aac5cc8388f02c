r"""The planned support region of a walk and the closest point of it, in closed form.

The support at a sample of the gait (:class:`jaxdmpc.gait.ZMPReference`) is the stance sole's
rectangle, half-size :data:`SOLE_HALF` around the stance foot, and in double support the
convex hull of both soles. Both are one set, described by a centre a and a segment d:

.. math::

    S(a, d) = \{a + \lambda d + e \;:\; \lambda \in [0, 1],\; |e_x| \le h_x,\; |e_y| \le h_y\},

the rectangle swept along the segment from a to a + d (d = 0 in single support). That holds
for two rectangles of one orientation, which the straight walk of :mod:`jaxdmpc.gait` has.

Closest point of S to p. With c = p - a, the squared distance to the rectangle centred at
a + lam d is f^2(lam) = sum_i (|c_i - lam d_i| - h_i)_+^2: convex and piecewise quadratic
in lam, its pieces bounded where an axis of c - lam d crosses +-h_i. Its minimum over [0, 1]
is at 0, 1, one of those four breaks, or the vertex of the piece with both axes outside (four
sign pairs): f is evaluated at these ten points, clipped to [0, 1], and the least taken. The
closest point is then a + lam d + clip(c - lam d, -h, h). Exact (in float32, two steps of
coordinate descent after the pick settle near-ties, :func:`_lambda`), no search, and written for
numpy and jax.numpy alike (``xp``): the metrics use it on the host, the constrained linear
MPC (:mod:`jaxdmpc.baselines.constrained_mpc`) projects on it in its ADMM iterations.

Units: m.
"""

from __future__ import annotations

import numpy as np

from .gait import LEFT, RIGHT, ZMPReference

SOLE_HALF = (0.08, 0.036)  # m, half-size of the iCub sole box (icub-models iCubGazeboV2_5)


def segments(ref: ZMPReference, k=None) -> tuple[np.ndarray, np.ndarray]:
    """(a, d) of the support at samples ``k`` (default all), shape=(len(k), 2) each, m: a the
    stance foot (the left one in double support), d the vector to the other foot in double
    support, 0 in single support."""
    k = np.arange(len(ref.t)) if k is None else np.atleast_1d(np.asarray(k))
    phase = ref.phase[k]
    a = np.where((phase == RIGHT)[:, None], ref.right[k], ref.left[k])
    d = np.where((phase == LEFT)[:, None], ref.left[k], ref.right[k]) - a
    return a, d


def _lambda(c, d, h, xp):
    """The lam in [0, 1] of the rectangle centre closest to each point, shape=c.shape[:-1]."""
    nonzero = d != 0
    safe = xp.where(nonzero, d, 1.0)
    breaks = [
        xp.where(nonzero[..., i], (c[..., i] - s * h[i]) / safe[..., i], 0.0)
        for i in range(2)
        for s in (1.0, -1.0)
    ]
    dd = xp.sum(d * d, axis=-1)
    dd_safe = xp.where(dd > 0, dd, 1.0)
    lead = (1,) * (c.ndim - 1)  # explicit ranks: the tests run with rank promotion raising
    vertices = [
        xp.where(dd > 0, xp.sum(d * (c - xp.stack([sx * h[0], sy * h[1]]).reshape(lead + (2,))),
                                axis=-1) / dd_safe, 0.0)
        for sx in (1.0, -1.0)
        for sy in (1.0, -1.0)
    ]  # fmt: skip
    zero = xp.zeros(c.shape[:-1], c.dtype)
    lam = xp.clip(xp.stack([zero, zero + 1.0, *breaks, *vertices], axis=-1), 0.0, 1.0)
    q = xp.abs(c[..., None, :] - lam[..., None] * d[..., None, :]) - h.reshape(lead + (1, 2))
    dist2 = xp.sum(xp.maximum(q, 0.0) ** 2, axis=-1)
    best = xp.argmin(dist2, axis=-1)
    lam = xp.take_along_axis(lam, best[..., None], axis=-1)[..., 0]
    # Two steps of exact coordinate descent (the box offset e, then lam given e): in float32
    # the argmin can pick a near-tie whose lam is off by sqrt(eps) times the distance
    # (measured: 7.7e-5 m at 0.38 m, d along one axis, the feet side by side); after them
    # 8.8e-8. In float64 they change nothing the tests can see (1e-16).
    hb = h.reshape(lead + (2,))
    for _ in range(2):
        e = xp.clip(c - lam[..., None] * d, -hb, hb)
        lam = xp.clip(xp.where(dd > 0, xp.sum(d * (c - e), axis=-1) / dd_safe, 0.0), 0.0, 1.0)
    return lam


def closest_point(p, a, d, half=SOLE_HALF, xp=np):
    """(q, dist): the point of S(a, d) closest to p and its distance, for arrays of points
    p, a, d of shape (..., 2) (m) and the sole half-size ``half`` (2,), m; ``xp`` is numpy
    or jax.numpy. dist is 0 inside."""
    h = xp.asarray(half, dtype=p.dtype)
    c = p - a
    lam = _lambda(c, d, h, xp)
    centre = lam[..., None] * d
    hb = h.reshape((1,) * (c.ndim - 1) + (2,))
    q = a + centre + xp.clip(c - centre, -hb, hb)
    return q, xp.sqrt(xp.sum((p - q) ** 2, axis=-1))


def distance(ref: ZMPReference, k, p) -> np.ndarray:
    """Distance (T,), m, of the points p (T, 2) to the planned support at samples k."""
    a, d = segments(ref, k)
    return closest_point(np.asarray(p, float), a, d)[1]
