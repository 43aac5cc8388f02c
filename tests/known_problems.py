"""Known problem instances shared by the tests (one place, STYLE.md point 8).

States are the nominal walking state of the default scenario and pushed variants: a push is
a lateral (or longitudinal) CoM velocity increment, in m/s. 0.6 m/s lateral moves the capture
point about 0.14 m, beyond the iCub's sole half-width: a strong push.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

import jaxdmpc as jd

PUSHES = {
    "nominal": (0.0, 0.0),
    "lateral_0.3": (0.0, 0.3),
    "lateral_0.6": (0.0, 0.6),
    "longitudinal_0.4": (0.4, 0.0),
    "diagonal": (-0.3, -0.4),
}


def walking_reference(cfg: jd.DMPCConfig) -> np.ndarray:
    """A ZMP reference in the middle of a walk: support switches to the left foot at step 20."""
    N = cfg.n_preview
    i = np.arange(N)
    zref = np.zeros((N, 2))
    zref[:, 0] = 0.0225 * i * cfg.dt / 0.3
    zref[:, 1] = np.where(i < 20, 0.0, 0.068)
    return zref


def walking_problem(cfg: jd.DMPCConfig, push=(0.0, 0.0), dtype=jnp.float32, **weights):
    c0 = np.array([[0.0, 0.0], [0.1, 0.05], [0.0, 0.0]])
    c0[1] += np.asarray(push)
    z0 = [0.53, 0.0, 0.0]
    w = jd.default_weights(dtype, **weights)
    return jd.make_problem(cfg, c0, z0, walking_reference(cfg), weights=w, dtype=dtype)
