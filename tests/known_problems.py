"""Known problem instances shared by the tests (one place: every test means the same states)."""

import numpy as np

from jaxdmpc import wbc
from jaxdmpc.benchmarks.states import PUSHES, walking_problem, walking_reference

__all__ = [
    "PD_KD",
    "PD_KP",
    "PUSHES",
    "pd_hold",
    "random_qp",
    "synthetic_rollout",
    "walking_problem",
    "walking_reference",
]

# PD gains that hold the iCub's standing pose in MJX (either implementation) and MuJoCo C.
# kd is bounded by explicit Euler: kd * dt / M_ii < 2, and the lightest joint (neck yaw) has
# M_ii ≈ 6.4e-3 kg m², so kd = 2 (kd dt / M_ii = 0.6); kp = 300 N m/rad keeps the robot up
# for 3 s (kp = 100 lets it fall).
PD_KP, PD_KD = 300.0, 2.0


def pd_hold(qpos, qvel, qref):
    """Joint torques of the PD law holding ``qref`` (free base: qpos[7:], qvel[6:])."""
    return PD_KP * (qref - qpos[7:]) - PD_KD * qvel[6:]


def random_qp(seed: int, n: int, m: int, p: int) -> wbc.QP:
    """Strictly convex Q, A (m, n) of full row rank (Gaussian), and inequalities with a
    strict interior: h = G x0 + slack in [0.1, 1] at a point x0 of the equalities."""
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((n, n))
    Q = M @ M.T / n + 0.1 * np.eye(n)
    c = rng.standard_normal(n)
    A = rng.standard_normal((m, n))
    x0 = rng.standard_normal(n)
    G = rng.standard_normal((p, n))
    return wbc.QP(Q, c, A, A @ x0, G, G @ x0 + rng.uniform(0.1, 1.0, p))


def kernel_inverse(M, jitter=None, mean_diag=None, gram=None):
    """``linalg.spd_inverse(M, jitter, mean_diag, gram=gram)`` by the code a GPU's batched
    call runs: the Pallas kernel of :mod:`jaxdmpc.gpu_inverse` on one matrix, in Pallas'
    interpreter (its order of operations, not a GPU's rounding; for a monkeypatch of a
    solver's ``spd_inverse``), the Gram term ``(G, w)`` formed inside it
    (``JAXDMPC_GRAM_IN_KERNEL=1``'s path). ``jitter`` defaults to ``linalg.JITTER``, as
    ``spd_inverse``'s."""
    import jax.numpy as jnp

    from jaxdmpc import gpu_inverse, linalg

    jitter = linalg.JITTER if jitter is None else jitter

    md = None if mean_diag is None else jnp.reshape(mean_diag, (1,))
    g = None if gram is None else (gram[0][None], gram[1][None])
    return gpu_inverse.batched_spd_inverse(M[None], jitter, md, gram=g, interpret=True)[0]


def synthetic_rollout(T, ref, **kw):
    """A closed-loop rollout record (:class:`jaxdmpc.sim.closed_loop.Rollout`'s numpy leaves)
    of T steps with known signals: the CoP 10 mm of noise about ``ref.zmp``, nu 0.2, loaded
    soles at rest, healthy controllers; ``kw`` replaces any step signal."""
    from jaxdmpc.sweep import _Slim

    rng = np.random.default_rng(0)
    base = dict(cop=ref.zmp + 0.01 * rng.standard_normal((T, 2)), nu=np.full(T, 0.2),
                com=np.tile([[[0.0, 0.0, 0.5]]], (T, 1, 1)),
                foot_force=np.ones((T, 2, 3)), foot_vel=np.zeros((T, 2, 3)),
                friction_use=np.zeros((T, 2)),
                fallen=np.zeros(T, bool), stopped=np.zeros(T, bool),
                wbc_converged=np.ones(T, bool), wbc_failed=np.zeros(T, bool))  # fmt: skip
    plans = _Slim(iterations=np.full(100, 8), flags=np.zeros((100, 5), bool),
                  failed=np.zeros(100, bool))  # fmt: skip
    return _Slim(steps=_Slim(base | kw), plans=plans)


def lmpc_plugin(nan_from: int = 10**9, nan_to: int = 10**9, r: float = 1e-6):
    """The built-in linear MPC (jerk weight ``r``) through the plug-in interface of
    :mod:`jaxdmpc.planners`, its command NaN at calls nan_from <= k < nan_to. It carries a
    call counter (reported as its iteration count) to show the carried state's rollback."""
    import jax.numpy as jnp

    from jaxdmpc.baselines import linear_mpc
    from jaxdmpc.planners import Command, Planner

    def step(ctx, n, inp):
        u = linear_mpc.solve(ctx.dt, inp.c, inp.zmp_ref, ctx.z_ref, r, inp.weights.gravity).U[0]
        bad = (inp.k >= nan_from) & (inp.k < nan_to)
        return n + 1.0, Command(u=jnp.where(bad, jnp.nan, u), iterations=n.astype(jnp.int32))

    return Planner(lambda ctx, inp: jnp.zeros((), jnp.float32), step)
