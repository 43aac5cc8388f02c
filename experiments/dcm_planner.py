r"""A planner of your own in jaxdmpc's loops: a DCM (capture point) tracking controller.

An example of the plug-in interface of :mod:`jaxdmpc.planners`, not one of the paper's
frameworks. Run it beside the DMPC on the default pushed walk, the reduced model or the MJX
iCub, from the repository root:

    jaxdmpc run --out out_dcm --set 'run.planners=["dmpc", "experiments/dcm_planner.py:PLANNER"]'

(add ``--set run.plant=reduced`` for the reduced model)
or name it in a sweep's ``planners``. The controller (Englsberger et al., "Three-dimensional
bipedal walking control based on divergent component of motion", 2015, in its planar form):

* the divergent component of motion xi = c + c'/omega, omega = sqrt(g / z_ref);
* its reference, the one stable solution of xi' = omega (xi - p) for the previewed ZMP
  reference p held over each sample of the preview grid, truncated at the horizon with the
  last sample held: xi_ref = sum_i (e^{-omega t_i} - e^{-omega t_{i+1}}) p_i
  + e^{-omega t_N} p_{N-1};
* the ZMP it asks for, p_d = p_0 + (1 + k / omega) (xi - xi_ref), which makes the DCM error
  decay as e^{-k t};
* the CoM acceleration that puts the ZMP there, c''_d = omega^2 (c - p_d), reached through a
  first-order lag of time constant ``tau``: the jerk u = (c''_d - c'') / tau.

Height and torso are the loop's (``height=False``, ``torso=False``), as for ZMP preview
control. The carried state is empty; the planner knows nothing of friction: ``weights.mu``
is unused, which is what a sweep over mu shows.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxdmpc.planners import Command, Planner

K_DCM = 3.0
"""DCM error decay rate k, 1/s (omega = 4.30 rad/s at the default 0.53 m height)."""
TAU = 0.05
"""Time constant of the acceleration lag, s: two planner periods of the reduced model, five
of the MJX closed loop."""


def dcm_reference(zmp_ref, omega, dt: float):
    """xi_ref at the first preview sample for the (N, 2) ZMP reference held over each dt."""
    n = zmp_ref.shape[0]
    t = jnp.arange(n + 1, dtype=zmp_ref.dtype) * dt
    e = jnp.exp(-omega * t)
    return (e[:-1] - e[1:]) @ zmp_ref + e[-1] * zmp_ref[-1]


def init(ctx, inp):
    return ()


def step(ctx, state, inp):
    omega = jnp.sqrt(inp.weights.gravity / ctx.z_ref)
    c, cd, cdd = inp.c[0], inp.c[1], inp.c[2]
    xi = c + cd / omega
    xi_ref = dcm_reference(inp.zmp_ref, omega, ctx.dt)
    p_d = inp.zmp_ref[0] + (1.0 + K_DCM / omega) * (xi - xi_ref)
    acc = omega**2 * (c - p_d)
    return state, Command(u=(acc - cdd) / TAU)


PLANNER = Planner(init, step, label="DCM tracking (example plug-in)")
