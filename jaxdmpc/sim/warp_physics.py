"""The iCub's physics on MJX's Warp implementation (``mjx.put_model(..., impl="warp")``).

MuJoCo MJX ships two implementations of ``mjx.step`` behind one API: the JAX one
(``impl="jax"``, what the closed loop of :mod:`jaxdmpc.sim.closed_loop` runs, split into its
stages so that the controller acts between them) and MuJoCo Warp (``impl="warp"``, the
vendored ``mujoco.mjx.third_party.mujoco_warp``; Warp kernels called through XLA's FFI, on an
NVIDIA GPU or, slowly, on the CPU). It needs the ``warp-lang`` package
(``pip install "jaxdmpc[warp]"``, which pins the version ``mujoco-mjx[warp]`` names).

This module gives the plain-physics reference of ``jaxdmpc bench rollout --physics-impls
warp``: the same ``MjModel`` and start state as the JAX implementation's, the same held
controls, ``n_steps`` calls of ``mjx.step`` in a ``lax.scan``, batched by ``jax.vmap`` (MJX's
Warp step defines its own batching rule: a batch is one call over ``nworld`` worlds).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ..errors import ConfigError

WARP_REQUIREMENT = 'warp-lang (pip install "jaxdmpc[warp]")'


def available() -> bool:
    """Whether MJX's Warp implementation can run here (``warp`` imports)."""
    from mujoco.mjx import warp as mjx_warp

    return bool(mjx_warp.WARP_INSTALLED)


def require() -> None:
    """Raise a :class:`ConfigError` naming the missing package unless :func:`available`."""
    if not available():
        raise ConfigError("physics_impls", "warp", f"needs {WARP_REQUIREMENT}")


def put(model: mujoco.MjModel, qpos: np.ndarray):
    """``(mjx.Model, mjx.Data)`` of the Warp implementation at ``qpos`` after ``mj_forward``.

    The model's overflow warnings (a printf in a kernel at every step where the constraint
    solver stops at ``opt.iterations``, which the iCub model's 4 Newton iterations reach by
    design, as in the JAX implementation) are switched off."""
    from mujoco import mjx

    require()
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    m = mjx.put_model(model, impl="warp")
    m = m.tree_replace({"opt._impl.warn_overflow": 0})
    d = mjx.put_data(model, data, impl="warp")
    return m, d


def rollout(model: mujoco.MjModel, qpos0: np.ndarray, control, n_steps: int):
    """``qpos (B, nq) -> qpos (B, nq)`` after ``n_steps`` Warp ``mjx.step`` calls, each with
    ``ctrl = control(qpos, qvel)`` (jax-traceable, one environment's arrays), each environment
    started at its own ``qpos`` at rest (other state: ``qpos0``'s forward). Pure and jit-able;
    the batch is one ``vmap``."""
    from mujoco import mjx

    m, d0 = put(model, qpos0)

    def one(qpos):
        def step(d, _):
            ctrl = jnp.asarray(control(d.qpos, d.qvel), d0.ctrl.dtype)
            return mjx.step(m, d.replace(ctrl=ctrl)), None

        d, _ = jax.lax.scan(step, d0.replace(qpos=qpos), None, length=n_steps)
        return d.qpos

    return jax.vmap(one)


def held_rollout(model: mujoco.MjModel, qpos0: np.ndarray, ctrl: np.ndarray, n_steps: int):
    """:func:`rollout` with ``ctrl`` held (the plain-physics reference of the benchmark)."""
    hold = jnp.asarray(ctrl, jnp.float32)
    return rollout(model, qpos0, lambda qpos, qvel: hold, n_steps)
