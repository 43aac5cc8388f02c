r"""Closed loop on the reduced models: each planner drives the previewed dynamics it plans with.

The plant is the set of jerk-driven triple integrators of section III.B (CoM horizontal c, CoM
height z, torso angles a), integrated exactly at the planner period dt, plus an external
force F(t) on the CoM (the push on the waist, applied at the CoM so it exerts no moment):

  c_{k+1} = c_k + dt c'_k + dt^2/2 (a^c_k + F_k/M) + dt^3/6 u_k,
  c'_{k+1} = c'_k + dt (a^c_k + F_k/M) + dt^2/2 u_k,   a^c_{k+1} = a^c_k + dt u_k,

a^c the commanded acceleration; the measured acceleration is a^c + F/M. The ground reaction
is F_c = M (c'' , z'' + g) - F_ext; from it and the momentum equation (3) with
Hdot_G = (I_x a''_x, I_y a''_y) the CoP and the required friction follow:

  p_x = c_x - (z F_cx + Hdot_y) / F_cz,  p_y = c_y - (z F_cy - Hdot_x) / F_cz,
  nu = ||F_c,xy|| / F_cz.

This is the comparison of the paper's Fig. 10-13 without the whole-body controller: what each
planner asks of the contact when its own model is exact. Planners (Fig. 7):

* ``zmp_preview``: Kajita's preview control on (c); height held by a stiff jerk PD on z;
  torso not controlled (a stays upright).
* ``linear_mpc``: Wieber's unconstrained linear MPC on (c); height and torso as above.
* ``constrained_mpc``: Wieber's linear MPC with the ZMP constrained to the planned support
  (:mod:`jaxdmpc.baselines.constrained_mpc`), warm-started from the shifted previous ADMM
  state; height and torso as above.
* ``dmpc``: the DMPC of :mod:`jaxdmpc.dual_decomposition`, warm-started from the shifted
  previous solution, gives (u, v, w).
* any other name: a :class:`jaxdmpc.planners.Planner` (registered or an import spec), called
  every dt with the measured state; its height and torso jerks are applied where it plans
  them, else height and torso as for the baselines.

One rollout is a ``lax.scan`` over control steps, written for one robot (vmap for batches).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import dual_decomposition as dd
from . import fused, planners
from .baselines import constrained_mpc, linear_mpc, zmp_preview
from .errors import ConfigError, StateError
from .gait import preview_window, push_profile
from .linalg import true_float32
from .metrics import CONTACT_FLOOR
from .preview import integrator
from .problem import DMPCConfig, PreviewProblem, Weights

# Poles of the height-holding jerk PD (rad/s): a triple pole at -HEIGHT_POLE, "stiff" relative
# to the 0.2-0.8 s of a step, slow enough to be stable with a zero-order hold at 25 ms.
HEIGHT_POLE = 8.0


class PlantState(NamedTuple):
    """Reduced-model plant. c: shape=(3, 2) (pos, vel, commanded acc); z: shape=(3,);
    a: shape=(3, 2) torso (angle, rate, acc)."""

    c: jnp.ndarray
    z: jnp.ndarray
    a: jnp.ndarray


class StepRecord(NamedTuple):
    """Per control step, each with leading shape (T,).

    c: (T, 3, 2) measured CoM state; z: (T, 3); a: (T, 3, 2); cop: (T, 2); zmp_ref: (T, 2);
    nu: (T,) required friction; force: (T, 3) push; normal: (T,) the ground's normal force
    M (z'' + g) - F_z, N, unfloored (at or below :data:`CONTACT_FLOOR` the contact is lost,
    and cop and nu are :func:`contact`'s floored quotients); iterations: (T,) DMPC iterations (0 for
    the baselines); flags: (T, 5) DMPC flags (converged, measured_outside_cone, nonfinite,
    line_search_failed, outside_cone; for ``constrained_mpc`` column 4 is "plan outside the
    support", :func:`jaxdmpc.baselines.constrained_mpc.flags`); log: DMPC IterationLog per
    step (T, max_iter) or None.
    """

    c: jnp.ndarray
    z: jnp.ndarray
    a: jnp.ndarray
    cop: jnp.ndarray
    zmp_ref: jnp.ndarray
    nu: jnp.ndarray
    force: jnp.ndarray
    normal: jnp.ndarray
    iterations: jnp.ndarray
    flags: jnp.ndarray
    log: dd.IterationLog | None


def measured(s: PlantState, force: jnp.ndarray, mass) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Measured (c (3, 2), z (3,)): the acceleration includes the push."""
    c = s.c.at[2].add(force[:2] / mass)
    z = s.z.at[2].add(force[2] / mass)
    return c, z


def normal_force(z, force, w: Weights):
    """The ground's normal force M (z'' + g) - F_z, N, shape=(): z the measured (3,) height
    state, force the (3,) push."""
    return w.mass * (z[2] + w.gravity) - force[2]


def contact(c, z, a, force, w: Weights):
    """(CoP (2,), nu ()) from the measured state and the push, see the module docstring.

    The normal force is floored at :data:`CONTACT_FLOOR`. A motion that would need the
    floor to pull (M (z'' + g) at or below the push's upward force; constraint (2) rules it
    out for the DMPC, and the baselines' stiff height PD keeps z'' near 0) therefore reads a
    CoP and a nu divided by 1e-6 N, metres and ratios in the thousands and beyond, rather
    than NaNs that would void the walk's metrics; :class:`StepRecord` keeps the unfloored
    force (``normal``), :func:`jaxdmpc.metrics.rollout_metrics` counts those steps
    (``contact_lost_steps``) and ``jaxdmpc run`` names them on its console line.
    """
    F = w.mass * jnp.concatenate([c[2], (z[2] + w.gravity)[None]]) - force
    hx, hy = w.inertia[0] * a[2, 0], w.inertia[1] * a[2, 1]
    Fz = jnp.maximum(F[2], CONTACT_FLOOR)
    px = c[0, 0] - (z[0] * F[0] + hy) / Fz
    py = c[0, 1] - (z[0] * F[1] - hx) / Fz
    nu = jnp.linalg.norm(F[:2]) / Fz
    return jnp.stack([px, py]), nu


def _integrate(x, u, f_over_m, dt):
    A, B = integrator(dt)
    A = jnp.asarray(A, x.dtype)
    B = jnp.asarray(B, x.dtype)
    shape = (3,) + (1,) * (x.ndim - 1)
    Bu = B.reshape(shape) * u[None]
    d = jnp.asarray([dt * dt / 2, dt, 0.0], x.dtype).reshape(shape) * f_over_m[None]
    return jnp.tensordot(A, x, axes=1) + Bu + d


def height_pd(z, z_ref, dt):
    """Jerk of the stiff height PD (triple pole at -HEIGHT_POLE)."""
    p = HEIGHT_POLE
    k = jnp.asarray([p**3, 3 * p**2, 3 * p], z.dtype)
    return -(k[0] * (z[0] - z_ref) + k[1] * z[1] + k[2] * z[2])


def _check_inputs(planner, zmp_ref, forces, rows, support, zmp_gains, cmpc, plant):
    """StateError/ConfigError naming the argument, before anything is traced: a short
    reference would be read clamped (``zmp_ref[k]`` past its end is its last row).
    ``plant``: (dt, z_ref, gravity), which the preview gains must match."""
    if forces.ndim != 2 or forces.shape[1] != 3:
        raise StateError("reduced_sim.forces", tuple(forces.shape), "shape (T, 3), N")
    want = f"shape (T + n_preview, 2) = ({rows}, 2) or longer (T = {forces.shape[0]} steps)"
    named = [("zmp_ref", zmp_ref)]
    if support is not None:
        named += [("support.a", support[0]), ("support.d", support[1])]
    for name, x in named:
        if x.ndim != 2 or x.shape[1] != 2 or x.shape[0] < rows:
            raise StateError(f"reduced_sim.{name}", tuple(x.shape), want)
    if planner == "zmp_preview":
        if zmp_gains is None:
            raise ConfigError(
                "reduced_sim.zmp_gains", None, "preview-control gains (zmp_preview.design)"
            )
        zmp_preview.check_gains(zmp_gains, *plant, prefix="reduced_sim.zmp_gains")
        # its window is rows k .. k + n_preview, which may reach further than the DMPC's N
        need = forces.shape[0] + max(rows - forces.shape[0], zmp_gains.n_preview)
        if zmp_ref.shape[0] < need:
            raise StateError(
                "reduced_sim.zmp_ref", tuple(zmp_ref.shape),
                f"shape ({need}, 2) or longer: T + the preview gains' n_preview "
                f"{zmp_gains.n_preview}",
            )  # fmt: skip
    if planner == "constrained_mpc" and (support is None or cmpc is None):
        field = "reduced_sim.support" if support is None else "reduced_sim.cmpc"
        raise ConfigError(field, None, "the support (a, d) and a ConstrainedMPCConfig")


@true_float32
def rollout(
    planner: str,
    cfg: DMPCConfig,
    weights: Weights,
    zmp_ref: jnp.ndarray,
    forces: jnp.ndarray,
    c0: jnp.ndarray,
    z_ref: float,
    zmp_gains: zmp_preview.ZMPPreviewGains | None = None,
    lmpc_r: float = 1e-6,
    keep_log: bool = False,
    support: tuple[jnp.ndarray, jnp.ndarray] | None = None,
    cmpc: constrained_mpc.ConstrainedMPCConfig | None = None,
) -> StepRecord:
    """Closed-loop rollout of one planner on the reduced model.

    Args:
      planner: a built-in name (:data:`jaxdmpc.planners.BUILTIN`) or one that
        :func:`jaxdmpc.planners.get` resolves to a :class:`~jaxdmpc.planners.Planner` (static).
      cfg: DMPC settings; ``cfg.dt`` is the control period of every planner (static).
      weights: the :class:`Weights` (mass, inertia, mu estimate, DMPC weights).
      zmp_ref: shape=(T + N, 2), ZMP reference sampled at dt (padded at the end).
      forces: shape=(T, 3), push force on the CoM at each step, N.
      c0: shape=(3, 2), initial CoM state. z_ref: CoM height reference, m.
      zmp_gains: preview-control gains (``planner="zmp_preview"``), designed at cfg.dt.
      lmpc_r: jerk weight of the linear MPC relative to the ZMP error.
      keep_log: also return the DMPC IterationLog of every step.
      support: ``(a, d)``, shape=(T + N, 2) each, the planned support at each sample
        (:func:`jaxdmpc.support.segments`, padded like ``zmp_ref``; ``constrained_mpc``, and
        :attr:`jaxdmpc.planners.PlannerInput.support_a` of a custom planner).
      cmpc: the constrained MPC's settings (static; ``constrained_mpc``).
    """
    dt, N = cfg.dt, cfg.n_preview
    dtype = zmp_ref.dtype
    T = forces.shape[0]
    w = weights
    plant = (dt, z_ref, w.gravity)
    _check_inputs(planner, zmp_ref, forces, T + N, support, zmp_gains, cmpc, plant)
    z0 = jnp.asarray([z_ref, 0.0, 0.0], dtype)
    plant0 = PlantState(jnp.asarray(c0, dtype), z0, jnp.zeros((3, 2), dtype))
    a_ref = jnp.zeros((N, 3, 2), dtype)
    zr = jnp.broadcast_to(jnp.asarray([z_ref, 0.0, 0.0], dtype), (N, 3))

    custom = planners.get(planner)
    custom = None if isinstance(custom, str) else custom
    ctx = planners.Context(dt, N, dt, float(z_ref), "reduced")

    def planner_input(c, z, a, k):
        seg = (None, None) if support is None else (
            preview_window(support[0], k, N), preview_window(support[1], k, N)
        )  # fmt: skip
        return planners.PlannerInput(c, z, a, preview_window(zmp_ref, k, N), *seg, w, k)

    if custom is not None:
        ctrl0 = custom.init(ctx, planner_input(plant0.c, z0, plant0.a, jnp.int32(0)))
    elif planner == "dmpc":
        p0 = PreviewProblem(plant0.c, z0, plant0.a, zmp_ref[1 : N + 1], zr, a_ref, w)
        ctrl0 = dd.init_state(cfg, p0)
    elif planner == "zmp_preview":
        win = preview_window(zmp_ref, 0, zmp_gains.n_preview, include_current=True)
        ctrl0 = zmp_preview.init(plant0.c, zmp_gains, win)
    elif planner == "linear_mpc":
        ctrl0 = jnp.zeros((), dtype)
    elif planner == "constrained_mpc":
        op = constrained_mpc.operator(dt, N, z_ref, w.gravity, cmpc, dtype)
        ctrl0 = constrained_mpc.cold_start(N, dtype)

    def body(carry, k):
        plant, ctrl_prev = carry
        ctrl = ctrl_prev
        f = forces[k]
        c_m, z_m = measured(plant, f, w.mass)
        ref = preview_window(zmp_ref, k, N)
        iters = jnp.int32(0)
        flags = jnp.zeros((5,), bool)
        log = None
        if custom is not None:
            ctrl, cmd = custom.step(ctx, ctrl, planner_input(c_m, z_m, plant.a, k))
            u, v, wj, iters, conv = planners.command_arrays(cmd, dtype)
            flags = flags.at[0].set(conv)
            v = v if custom.height else height_pd(z_m, z_ref, dt)
            wj = wj if custom.torso else jnp.zeros((2,), dtype)
        elif planner == "dmpc":
            p = PreviewProblem(c_m, z_m, plant.a, ref, zr, a_ref, w)
            init = dd.warm_start(cfg, p, ctrl, 1)
            sol = fused.solve_by_kernel(cfg, p, init)
            u, v, wj = sol.U[0], sol.V[0], sol.W[0]
            ctrl = sol.state
            iters = sol.iterations
            flags = jnp.stack(list(sol.flags))
            log = sol.log if keep_log else None
        elif planner == "zmp_preview":
            win = preview_window(zmp_ref, k, zmp_gains.n_preview, include_current=True)
            ctrl, u, _ = zmp_preview.step(zmp_gains, ctrl._replace(x=c_m), win)
            v = height_pd(z_m, z_ref, dt)
            wj = jnp.zeros((2,), dtype)
        elif planner == "constrained_mpc":
            seg_a = preview_window(support[0], k, N)
            seg_d = preview_window(support[1], k, N)
            warm = constrained_mpc.shift(ctrl, 1)
            sol = constrained_mpc.solve(cmpc, op, c_m, ref, seg_a, seg_d, warm)
            u, ctrl = sol.U[0], sol.state
            iters = jnp.int32(cmpc.iterations)
            flags = constrained_mpc.flags(sol)
            v = height_pd(z_m, z_ref, dt)
            wj = jnp.zeros((2,), dtype)
        else:
            u = linear_mpc.solve(dt, c_m, ref, z_ref, lmpc_r, w.gravity).U[0]
            v = height_pd(z_m, z_ref, dt)
            wj = jnp.zeros((2,), dtype)
        if planner != "dmpc":  # the DMPC's own solve falls back and flags (finish)
            # A non-finite baseline command or carried state (a NaN reference or state) is
            # flagged as the DMPC's is (flags[2], "nonfinite", and not converged) and replaced
            # by zero jerks, the previous controller state kept: it must not enter the plant
            # for the rest of the run. (The constrained MPC and a custom planner set flags[0]
            # of their own.)
            ok = dd._finite(u, v, wj) & dd._finite(ctrl)
            u, v = jnp.where(ok, u, 0.0), jnp.where(ok, v, 0.0)
            wj = jnp.where(ok, wj, 0.0)
            ctrl = jax.tree.map(lambda new, old: jnp.where(ok, new, old), ctrl, ctrl_prev)
            flags = flags.at[2].set(~ok).at[0].set(flags[0] & ok)
        cop, nu = contact(c_m, z_m, plant.a, f, w)
        fm = f / w.mass
        new = PlantState(
            _integrate(plant.c, u, fm[:2], dt),
            _integrate(plant.z, v, fm[2], dt),
            _integrate(plant.a, wj, jnp.zeros((2,), dtype), dt),
        )
        normal = normal_force(z_m, f, w)
        rec = StepRecord(c_m, z_m, plant.a, cop, zmp_ref[k], nu, f, normal, iters, flags, log)
        return (new, ctrl), rec

    _, recs = jax.lax.scan(body, (plant0, ctrl0), jnp.arange(T))
    return recs


push_forces = push_profile
"""The pushes sampled at t, shape=(T, 3): :func:`jaxdmpc.gait.push_profile`."""
