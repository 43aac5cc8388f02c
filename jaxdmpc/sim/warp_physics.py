"""The iCub's physics on MJX's Warp implementation (``mjx.put_model(..., impl="warp")``).

MuJoCo MJX ships two implementations of ``mjx.step`` behind one API: the JAX one
(``impl="jax"``, what the closed loop of :mod:`jaxdmpc.sim.closed_loop` runs, split into its
stages so that the controller acts between them) and MuJoCo Warp (``impl="warp"``, the
vendored ``mujoco.mjx.third_party.mujoco_warp``; Warp kernels called through XLA's FFI, on an
NVIDIA GPU or, slowly, on the CPU). It needs the ``warp-lang`` package
(``pip install "jaxdmpc[warp]"``, which pins the version ``mujoco-mjx[warp]`` names).

This module gives the plain-physics reference of ``jaxdmpc bench rollout --physics-impls
warp``: the same ``MjModel`` and start state as the JAX implementation's, ``n_steps`` calls of
``mjx.step`` in a ``lax.scan``, batched by ``jax.vmap`` (MJX's Warp step defines its own
batching rule: a batch is one call over ``nworld`` worlds).

Capacities. Warp allocates its contacts for all worlds together (``naconmax``; MJX's default,
48, is six standing iCubs' worth) and its constraint rows per world (``njmax``); a contact or
row beyond them is dropped, and the robot sinks through the floor. :func:`put` sizes both for
``n_worlds`` worlds of :data:`CONTACTS_PER_WORLD` contacts, and :func:`rollout` returns each
world's overflow flags (Warp's own bitmask, OR-ed over the steps), so a run that overflowed
is reported, not timed as if it were the same physics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ..errors import ConfigError

WARP_REQUIREMENT = 'warp-lang (pip install "jaxdmpc[warp]")'
# Contacts one world may hold: 8 when standing (4 sole corners a foot), more when a fallen
# robot's links touch the floor; 32 is four times the standing count.
CONTACTS_PER_WORLD = 32
# Constraint rows a contact may need (a pyramidal cone of condim 4 has 6; the iCub's soles
# have condim 3, 4 rows).
ROWS_PER_CONTACT = 6


def available() -> bool:
    """Whether MJX's Warp implementation can run here (``warp`` and the vendored MuJoCo Warp
    both import)."""
    from mujoco.mjx import warp as mjx_warp

    return bool(mjx_warp.WARP_INSTALLED) and mjx_warp.mujoco_warp is not None


def require(field: str = "physics_impls") -> None:
    """Raise a :class:`ConfigError` on ``field`` unless :func:`available`."""
    if not available():
        raise ConfigError(field, "warp", f"'jax', or 'warp' once {WARP_REQUIREMENT} is installed")


def naconmax(n_worlds: int) -> int:
    """Contacts :func:`put` allocates for ``n_worlds`` worlds together."""
    return CONTACTS_PER_WORLD * int(n_worlds)


def serious_overflows() -> int:
    """Warp's overflow bits that change the physics: all but the solver's and the line
    search's iteration limits, which the iCub model's 4 Newton iterations reach by design (the
    JAX implementation stops there too)."""
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType as ot

    return int(ot.ALL & ~(ot.ITERATIONS | ot.LS_ITERATIONS))


def put(model: mujoco.MjModel, qpos: np.ndarray, n_worlds: int = 1):
    """``(mjx.Model, mjx.Data)`` of the Warp implementation at ``qpos`` after ``mj_forward``,
    with room for ``n_worlds`` worlds (see the module's Capacities). Warp's printed warnings
    are kept for the serious overflows only (:func:`serious_overflows`)."""
    from mujoco import mjx

    require("impl")
    if not (isinstance(n_worlds, int | np.integer) and n_worlds >= 1):
        raise ConfigError("n_worlds", n_worlds, "a positive integer")
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    m = mjx.put_model(model, impl="warp")
    m = m.tree_replace({"opt._impl.warn_overflow": serious_overflows()})
    njmax = ROWS_PER_CONTACT * CONTACTS_PER_WORLD + model.nv + 6 * model.neq
    d = mjx.put_data(model, data, impl="warp", naconmax=naconmax(n_worlds), njmax=njmax)
    return m, d


def rollout(model: mujoco.MjModel, qpos0: np.ndarray, control, n_steps: int, n_worlds: int):
    """``qpos (B, nq) -> (qpos (B, nq), overflow (B,) int32)`` after ``n_steps`` Warp
    ``mjx.step`` calls, each with ``ctrl = control(qpos, qvel)`` (jax-traceable, one
    environment's arrays), each environment started at its own ``qpos`` at rest (other
    state: ``qpos0``'s forward); ``B <= n_worlds``. ``overflow``: each world's
    :func:`serious_overflows` bits, OR-ed over the steps (0: the physics ran within capacity).
    Pure and jit-able; the batch is one ``vmap``."""
    from mujoco import mjx

    m, d0 = put(model, qpos0, n_worlds)
    serious = jnp.int32(serious_overflows())

    def one(qpos):
        def step(carry, _):
            d, flags = carry
            ctrl = jnp.asarray(control(d.qpos, d.qvel), d0.ctrl.dtype)
            d = mjx.step(m, d.replace(ctrl=ctrl))
            flags = flags | (jnp.max(d._impl.overflow).astype(jnp.int32) & serious)
            return (d, flags), None

        (d, flags), _ = jax.lax.scan(
            step, (d0.replace(qpos=qpos), jnp.int32(0)), None, length=n_steps
        )
        return d.qpos, flags

    return jax.vmap(one)


def held_rollout(
    model: mujoco.MjModel, qpos0: np.ndarray, ctrl: np.ndarray, n_steps: int, n_worlds: int
):
    """:func:`rollout` with ``ctrl`` held (the plain-physics reference of the benchmark)."""
    hold = jnp.asarray(ctrl, jnp.float32)
    return rollout(model, qpos0, lambda qpos, qvel: hold, n_steps, n_worlds)
