r"""Constraint (2) and its projector.

Constraint (2), z''(t) > -g, keeps the normal contact force positive (eq. (1)). It is enforced
on every previewed step as the closed inequality z''_i >= -g + margin, i = 1..m.

With the jerk horizon V, the previewed accelerations are z''_i = z''_0 + dt sum_{j<i} v_j: an
invertible lower-triangular map. In acceleration coordinates the feasible set is a box, so the
projector Pi_g^m of Fig. 4 is computed exactly there: clip each previewed acceleration to the
bound and difference back to jerks. It is the Euclidean projection in acceleration coordinates
(the metric ||L dV||, L the map above), idempotent, the identity on feasible V, and it only
raises accelerations, so it never moves a point out of the friction cone of eq. (6).
"""

from __future__ import annotations

import jax.numpy as jnp

from .preview import jerks_from_accelerations


def vertical_accelerations(z_acc0, V: jnp.ndarray, dt: float) -> jnp.ndarray:
    """Previewed z'' at steps 1..m from the measured z''_0 and jerks V, shape=(m,)."""
    return jnp.asarray(z_acc0, V.dtype) + jnp.asarray(dt, V.dtype) * jnp.cumsum(V)


def project_vertical(z_acc0, V: jnp.ndarray, dt: float, lower_bound) -> jnp.ndarray:
    """Pi_g^m: the jerks closest to V (acceleration metric) whose z'' >= lower_bound."""
    acc = vertical_accelerations(z_acc0, V, dt)
    acc = jnp.maximum(acc, jnp.asarray(lower_bound, V.dtype))
    return jerks_from_accelerations(z_acc0, acc, dt)


def vertical_violation(z_acc0, V: jnp.ndarray, dt: float, lower_bound) -> jnp.ndarray:
    """max_i (lower_bound - z''_i)^+, shape=(): 0 when constraint (2) holds."""
    acc = vertical_accelerations(z_acc0, V, dt)
    return jnp.max(jnp.maximum(lower_bound - acc, 0.0))
