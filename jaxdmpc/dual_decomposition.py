r"""The DMPC solve: problem (11a) by dual decomposition (12)-(14), then the torso stage (11b).

Problem (12) gives the balance subproblem local copies: (U, Theta) for G^b over n_b steps and
(Phi, V) for G^s over n_s steps, coupled on the first n = min(n_b, n_s) steps by
Phi = U, Theta = V with multipliers phi, theta. Each iteration of Fig. 4 runs, in parallel,

* (14a) one projected-gradient step on J^b = G^b(U, Theta) + theta^T Theta^n - phi^T U^n,
* (14b) one projected-gradient step on J^s = G^s(Phi, V) + phi^T Phi^n - theta^T V^n,
* (14c), (14d) the dual ascent phi += S_phi (Phi^n - U^n), theta += S_theta (Theta^n - V^n),

each primal step in the metric of :mod:`jaxdmpc.preconditioning` (or the identity with
``preconditioner="none"``), projected on constraint (2) by :func:`constraints.project_vertical`,
with Armijo backtracking (the trials one after another, or with ``line_search="parallel"``
all at once, the first sufficient taken: the same step). The slippage step starts at most
at 0.9 times the distance to the friction-cone boundary (:func:`objectives.cone_step_limit`),
so h^s is never evaluated outside its domain. ``scheme="admm"`` adds
rho/2 ||Phi - U||^2 + rho/2 ||Theta - V||^2 to both subproblems, runs them Gauss-Seidel
(b then s), and uses the dual step rho.

Iterations run in ``lax.scan`` blocks of ``metric_period`` (the metrics are rebuilt at each
block; the first blocks are ``metric_first_blocks`` long where those are set) inside a
``lax.while_loop`` over at most ``max_iter`` iterations; once the consensus
residuals ||Phi^n - U^n|| / ||U^n|| and ||Theta^n - V^n|| / ||V^n||, both relative
projected-gradient steps and the relative change of the iterate are below tolerance, the state
freezes, and the loop ends when every instance of a vmapped batch has (jit- and vmap-friendly
early stop). The returned
(U, V) is the admissible solution ((U + Phi)/2, (V + Theta)/2) on the coupled steps, extended
by the subproblem that owns the rest of the horizon, and projected on (2).

First guess: the unconstrained linear MPC (:mod:`jaxdmpc.baselines.linear_mpc`) for U, the
height-tracking LQ solution for V; or the shifted previous solution (:func:`warm_start`).
Problem (11b) is a quadratic in W: it is solved exactly by one Newton step.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import objectives as obj
from . import preconditioning
from .baselines import linear_mpc
from .constraints import project_vertical, vertical_accelerations, vertical_violation
from .linalg import spd_inverse_guarded, spd_solve, true_float32
from .preview import condensed_maps, preview, preview_many
from .problem import DMPCConfig, PreviewProblem, block_end, blocks_for

CONSENSUS_FLOOR = 1e-3  # m/s^3: below this jerk norm a relative residual is taken absolute.
ADMM_BALANCE = 10.0  # residual-balancing ratio that triggers a change of rho.
ADMM_FACTOR = 2.0  # factor by which rho is raised or lowered.
# The slippage step starts at this fraction of the distance to the friction-cone boundary, so
# that h^s (6) is finite at the first trial and a halving never crosses the boundary.
CONE_STEP_FRACTION = 0.9
# A subproblem step whose first-order decrease is below this many ulps of J counts as
# stationary to the dtype's precision (float32: 1e-5 relative).
FLAT_ROUNDING = 100.0
# The bound-constrained height QP of the first guess: at most this many two-metric projected
# Newton steps, stopping at this relative projected step (float32 resolves ~1e-6).
HEIGHT_QP_ITERS = 20
HEIGHT_QP_TOL = 1e-5


class DMPCState(NamedTuple):
    """Iterate of problem (13).

    Attributes:
      U: shape=(n_b, 2), dtype=float. Theta: shape=(n_b,).
      Phi: shape=(n_s, 2). V: shape=(n_s,).
      phi: shape=(n, 2). theta: shape=(n,).
      rho: shape=(), the augmented-Lagrangian penalty (``scheme="admm"``; adapted by residual
        balancing), carried but unused by the paper's scheme.
    """

    U: jnp.ndarray
    Theta: jnp.ndarray
    Phi: jnp.ndarray
    V: jnp.ndarray
    phi: jnp.ndarray
    theta: jnp.ndarray
    rho: jnp.ndarray


class IterationLog(NamedTuple):
    """Per-iteration diagnostics, each shape=(max_iter,) (the material of Fig. 5 and 6).

    Values after convergence repeat the converged iterate.

    Attributes:
      J_b, J_s: subproblem objectives (14a), (14b) after the step.
      G_b, G_s: the regularised costs G^b, G^s after the step.
      res_u: ||Phi^n - U^n|| / ||U^n||. res_v: ||Theta^n - V^n|| / ||V^n||.
      step_b, step_s: accepted line-search step sizes.
      ls_b, ls_s: trials of each line search up to the accepted step, halvings + 1 (int32);
        ``line_search="parallel"`` evaluates all ls_max + 1 trials and logs the same count.
      stat_b, stat_s: relative projected-gradient step (stationarity measure).
    """

    J_b: jnp.ndarray
    J_s: jnp.ndarray
    G_b: jnp.ndarray
    G_s: jnp.ndarray
    res_u: jnp.ndarray
    res_v: jnp.ndarray
    step_b: jnp.ndarray
    step_s: jnp.ndarray
    ls_b: jnp.ndarray
    ls_s: jnp.ndarray
    stat_b: jnp.ndarray
    stat_s: jnp.ndarray


class DMPCFlags(NamedTuple):
    """Status flags, each shape=(), dtype=bool.

    Attributes:
      converged: tolerances met within max_iter.
      measured_outside_cone: the measured (c'', z'') already violates F_t < mu F_n (eq. (6)
        is undefined at step 0; the preview from step 1 is still kept inside).
      nonfinite: a NaN or inf appeared; the returned trajectories are the first guess
        (the initial state's; zero jerks and torso where that is non-finite too).
      line_search_failed: some step found no sufficient decrease within ls_max halvings.
      outside_cone: the returned (U, V) leaves the friction cone on the n_s steps.
    """

    converged: jnp.ndarray
    measured_outside_cone: jnp.ndarray
    nonfinite: jnp.ndarray
    line_search_failed: jnp.ndarray
    outside_cone: jnp.ndarray


class DMPCSolution(NamedTuple):
    """Result of :func:`solve`.

    Attributes:
      U: shape=(N, 2), CoM horizontal jerks. V: shape=(N,), CoM vertical jerks.
      W: shape=(n_t, 2), torso jerks from (11b).
      cost: shape=(), objective of (11a) at (U, V). cost_t: shape=(), G^t at (U, V, W).
      iterations: shape=(), int32, iterations run before the stop (max_iter if none).
      state: final :class:`DMPCState` (for :func:`warm_start`).
      log: :class:`IterationLog`. flags: :class:`DMPCFlags`.
    """

    U: jnp.ndarray
    V: jnp.ndarray
    W: jnp.ndarray
    cost: jnp.ndarray
    cost_t: jnp.ndarray
    iterations: jnp.ndarray
    state: DMPCState
    log: IterationLog
    flags: DMPCFlags


# ----------------------------------------------------------------------------- objectives
def _consensus_terms(cfg: DMPCConfig, U, Theta, Phi, V, phi, theta, rho):
    """phi^T (Phi - U) + theta^T (Theta - V) on the coupled steps, plus the ADMM penalty.

    The Lagrangian's coupling terms of (12); each subproblem (13a), (13b) keeps the part that
    depends on its own variables (the other part is a constant there).
    """
    n = cfg.n_couple
    dU, dV = Phi[:n] - U[:n], Theta[:n] - V[:n]
    terms = jnp.sum(phi * dU) + jnp.sum(theta * dV)
    if cfg.scheme == "admm":
        terms = terms + 0.5 * rho * (jnp.sum(dU**2) + jnp.sum(dV**2))
    return terms


def _consensus_ray(cfg: DMPCConfig, e_u, e_v, f_u, f_v, phi, theta, rho, alphas):
    """The change of :func:`_consensus_terms` for each a of ``alphas`` when the differences
    (Phi - U, Theta - V) on the coupled steps, now (e_u, e_v), move to (e_u + a f_u, e_v + a f_v):
    affine in a (quadratic with the ADMM penalty), in closed form."""
    a = jnp.asarray(alphas, e_u.dtype)
    d = a * (jnp.sum(phi * f_u) + jnp.sum(theta * f_v))
    if cfg.scheme == "admm":
        lin = jnp.sum(e_u * f_u) + jnp.sum(e_v * f_v)
        quad = jnp.sum(f_u * f_u) + jnp.sum(f_v * f_v)
        d = d + rho * a * (lin + 0.5 * a * quad)
    return d


def J_balance(cfg: DMPCConfig, p: PreviewProblem, U, Theta, phi, theta, Phi, V, rho=None):
    """J^b of (14a) (plus the ADMM penalty), up to a constant in (U, Theta); returns (J, G^b)."""
    G = obj.G_balance(cfg, p, U, Theta)
    return G + _consensus_terms(cfg, U, Theta, Phi, V, phi, theta, rho), G


def J_slippage(cfg: DMPCConfig, p: PreviewProblem, Phi, V, phi, theta, U, Theta, rho=None):
    """J^s of (14b) (plus the ADMM penalty), up to a constant in (Phi, V); returns (J, G^s)."""
    G = obj.G_slippage(cfg, p, Phi, V)
    return G + _consensus_terms(cfg, U, Theta, Phi, V, phi, theta, rho), G


# ----------------------------------------------------------------------------- one step
class _Step(NamedTuple):
    x: tuple
    J: jnp.ndarray
    G: jnp.ndarray
    alpha: jnp.ndarray
    evals: jnp.ndarray
    stat: jnp.ndarray
    failed: jnp.ndarray
    flat: jnp.ndarray


def _norm(*xs):
    return jnp.sqrt(sum(jnp.sum(x * x) for x in xs))


def _projected_step(fun, x, direction, project, cfg, cap=None, ray=None, clip_free=None) -> _Step:
    """One scaled projected-gradient step on fun(h, v) -> (J, G), with Armijo backtracking.

    x = (h, v): horizontal jerks (m, 2) and vertical jerks (m,); ``direction(gh, gv)`` the
    scaled descent direction; ``project`` applies constraint (2) to v; ``cap(dh, dv)`` an
    upper bound on the step (the friction-cone boundary), or None.

    ``line_search="ray"`` (with ``ray`` and ``clip_free`` given): ``ray(dh, dv, alphas)``
    returns (J, G) at (h + a dh, v + a dv) minus (J, G) at (h, v), for every trial a at once,
    in closed form (:func:`objectives.G_balance_ray`, :func:`objectives.G_slippage_ray`);
    ``clip_free(v, dv, a0)`` is True where the projector moves no point of the segment
    [v, v + a0 dv] (constraint (2) is linear in v, so both ends suffice). There every trial is
    the unprojected one and the ray's values are the trials' own; elsewhere the trials are
    evaluated one after another as ``"sequential"`` does, in a loop that under ``vmap`` runs
    only as long as its slowest such instance, and not at all where the whole batch is clip
    free. The accepted step is the sequential search's (the first sufficient trial), up to
    float32 rounding: Armijo's test compares J0 + dJ with J0 + sigma a g.d, as the sequential
    search compares its trial's J, so a change below the rounding of J passes as no increase,
    where two rounded evaluations of J^b differ by a few ulps either way and reject the trial
    (the sequential search's exhausted halvings near convergence, BENCHMARKS.md).

    ``flat`` in the result: the line search found no sufficient decrease, J is finite and
    the direction's first-order decrease -(g . d), non-negative for a descent direction
    (both metrics' steps, the two-metric one on the active set too), is below FLAT_ROUNDING
    ulps of |J|: the iterate is at the rounding of J in this dtype, and the convergence test
    takes that as stationary (elsewhere the tolerances decide, as before).
    """
    h, v = x
    (J0, G0), (gh, gv) = jax.value_and_grad(fun, argnums=(0, 1), has_aux=True)(h, v)
    dh, dv = direction(gh, gv)
    full_v = project(v + dv)
    stat = _norm(dh, full_v - v) / jnp.maximum(_norm(h, v), CONSENSUS_FLOOR)
    # The direction's first-order decrease is within the rounding of J (see the docstring).
    # Unprojected: a clip that turns the step uphill (the "project" step's stall away from
    # the optimum) must not read as flat.
    predicted = -(jnp.sum(gh * dh) + jnp.sum(gv * dv))
    tiny = (
        jnp.isfinite(J0)
        & (predicted >= 0)
        & (predicted <= FLAT_ROUNDING * jnp.finfo(h.dtype).eps * jnp.abs(J0))
    )
    alpha0 = jnp.asarray(1.0, h.dtype)
    if cap is not None:
        alpha0 = jnp.minimum(alpha0, cap(dh, dv))

    def trial(alpha):
        th = h + alpha * dh
        tv = project(v + alpha * dv)
        Jt, Gt = fun(th, tv)
        decrease = jnp.sum(gh * (th - h)) + jnp.sum(gv * (tv - v))
        # Where the projection on (2) turns the step uphill to first order (decrease > 0),
        # Armijo's test would accept an increase of J: accept no increase at all there.
        decrease = jnp.minimum(decrease, 0.0)
        ok = jnp.isfinite(Jt) & (Jt <= J0 + cfg.ls_sigma * decrease)
        return th, tv, Jt, Gt, ok

    if cfg.line_search == "ray" and ray is not None:
        alphas = alpha0 * jnp.asarray(cfg.ls_beta, h.dtype) ** jnp.arange(cfg.ls_max + 1)
        dJ, dG = ray(dh, dv, alphas)
        slope = jnp.minimum(alphas * (jnp.sum(gh * dh) + jnp.sum(gv * dv)), 0.0)
        oks = jnp.isfinite(dJ) & (J0 + dJ <= J0 + cfg.ls_sigma * slope)
        k_ray = jnp.where(jnp.any(oks), jnp.argmax(oks), cfg.ls_max).astype(jnp.int32)
        # the ray's closed forms assume a finite J at the iterate (inside the friction cone);
        # elsewhere the exact trials decide, as in the sequential search
        fast = clip_free(v, dv, alpha0) & jnp.isfinite(J0)

        # Where the projector acts on the segment, the sequential search (its trials in the
        # loop, none where the whole batch is clip free).
        def cond(c):
            return c[3]

        def body(c):
            k, alpha, _, _ = c
            t = trial(alpha)
            done = t[4] | (k >= cfg.ls_max)
            return jnp.where(done, k, k + 1), jnp.where(done, alpha, alpha * cfg.ls_beta), t, ~done

        start = (h, v, J0, G0, jnp.asarray(False))
        k_seq, a_seq, t_seq, _ = jax.lax.while_loop(
            cond, body, (jnp.int32(0), alpha0, start, ~fast)
        )
        a_ray = alphas[k_ray]
        th = jnp.where(fast, h + a_ray * dh, t_seq[0])
        tv = jnp.where(fast, project(v + a_ray * dv), t_seq[1])
        Jt = jnp.where(fast, J0 + dJ[k_ray], t_seq[2])
        Gt = jnp.where(fast, G0 + dG[k_ray], t_seq[3])
        ok = jnp.where(fast, oks[k_ray], t_seq[4])
        k = jnp.where(fast, k_ray, k_seq)
        alpha = jnp.where(fast, a_ray, a_seq)
    elif cfg.line_search == "parallel":
        # Every trial step alpha0 beta^k, k = 0..ls_max, at once; the first sufficient one is
        # the step the sequential search accepts, and k its number of halvings.
        alphas = alpha0 * jnp.asarray(cfg.ls_beta, h.dtype) ** jnp.arange(cfg.ls_max + 1)
        trials = jax.vmap(trial)(alphas)
        oks = trials[4]
        k = jnp.where(jnp.any(oks), jnp.argmax(oks), cfg.ls_max).astype(jnp.int32)
        th, tv, Jt, Gt, ok = jax.tree.map(lambda x: x[k], trials)
        alpha = alphas[k]
    else:

        def cond(c):
            k, _, t = c
            return (~t[4]) & (k < cfg.ls_max)

        def body(c):
            k, alpha, _ = c
            alpha = alpha * cfg.ls_beta
            return k + 1, alpha, trial(alpha)

        k, alpha, (th, tv, Jt, Gt, ok) = jax.lax.while_loop(
            cond, body, (jnp.int32(0), alpha0, trial(alpha0))
        )
    # No sufficient decrease: keep the iterate (a zero step is always admissible).
    th = jnp.where(ok, th, h)
    tv = jnp.where(ok, tv, v)
    Jt = jnp.where(ok, Jt, J0)
    Gt = jnp.where(ok, Gt, G0)
    alpha = jnp.where(ok, alpha, 0.0)
    # flat: the line search found no decrease, and none was there to find in this dtype
    return _Step((th, tv), Jt, Gt, alpha, k + 1, stat, ~ok, tiny & ~ok)


# ----------------------------------------------------------------------------- first guess
def _height_lq(cfg: DMPCConfig, p: PreviewProblem) -> jnp.ndarray:
    """argmin_V H^z_N(V) + H^v_N(V) s.t. (2): the height-tracking first guess, shape=(N,).

    The unconstrained minimiser clipped by the projector is no guess where (2) binds: with a
    stiff height reference below the CoM it drops at -g for a step and then accelerates at
    +300 m/s^2 (the clip removes the fall and keeps the rebound; G^b then starts at 3e8, beyond
    what float32 line searches resolve). So the bound-constrained QP is solved, by the
    two-metric projected Newton method of the DMPC's own steps from the clipped minimiser;
    where nothing binds it is that minimiser and the loop stops at once.
    """
    N, w, dtype = cfg.n_preview, p.weights, p.c0.dtype
    m = condensed_maps(cfg.dt, N)
    mats = [
        (jnp.asarray(P, dtype), jnp.asarray(X, dtype))
        for P, X in ((m.u_pos, m.x_pos), (m.u_vel, m.x_vel), (m.u_acc, m.x_acc))
    ]
    H = 2 * w.omega_v * jnp.eye(N, dtype=dtype)
    rhs = jnp.zeros(N, dtype)
    for j, (P, X) in enumerate(mats):
        wj = w.Omega_z[j] ** 2
        H = H + 2 * wj * jnp.dot(P.T, P, precision="highest")
        free = jnp.dot(X, p.z0, precision="highest") - p.z_ref[:, j]
        rhs = rhs - 2 * wj * jnp.dot(P.T, free, precision="highest")
    K = spd_inverse_guarded(H)  # condition 1.5e8 on a stiff height reference, in float32
    lb = -w.gravity + cfg.accel_margin
    proj = lambda V: project_vertical(p.z0[2], V, cfg.dt, lb)  # noqa: E731
    none = jnp.zeros((0, 2), dtype)

    def f(_, V):
        J = 0.5 * jnp.dot(V, jnp.dot(H, V, precision="highest")) - jnp.dot(rhs, V)
        return J, J

    def body(c):
        V, k, _ = c

        def direction(gh, gV):
            d0 = -jnp.dot(K, gV, precision="highest")
            return preconditioning.two_metric(K, p.z0[2], V, gV, gh, d0, cfg.dt, lb)

        st = _projected_step(f, (none, V), direction, proj, cfg)
        return st.x[1], k + 1, st.stat

    V0 = proj(jnp.dot(K, rhs, precision="highest"))
    inf = jnp.asarray(jnp.inf, dtype)
    V, _, _ = jax.lax.while_loop(
        lambda c: (c[1] < HEIGHT_QP_ITERS) & (c[2] > HEIGHT_QP_TOL), body, (V0, 0, inf)
    )
    return V


@true_float32
def first_guess(cfg: DMPCConfig, p: PreviewProblem) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(U (N, 2), V (N,)): linear MPC at the measured height, and the height LQ."""
    w = p.weights
    r = w.omega_u / (w.omega_b * w.gravity**2)
    U = linear_mpc.solve(cfg.dt, p.c0, p.zmp_ref, p.z0[0], r, w.gravity).U
    return U, _height_lq(cfg, p)


def _feasible_phi(cfg: DMPCConfig, p: PreviewProblem, Phi, V) -> jnp.ndarray:
    """Pull Phi toward 'c'' = 0 from step 1' until (Phi, V) is inside the friction cone."""
    w = p.weights
    zero = jnp.zeros_like(Phi).at[0].set(-p.c0[2] / cfg.dt)
    c_zero = preview(p.c0, zero, cfg.dt, cfg.preview_method)
    z = preview(p.z0, V, cfg.dt, cfg.preview_method)
    d = preview(jnp.zeros_like(p.c0), Phi - zero, cfg.dt, cfg.preview_method)
    amax = obj.cone_step_limit(c_zero.acc, d.acc, z.acc, jnp.zeros_like(z.acc), w.mu, w.gravity)
    t = jnp.where(amax > 1.0, 1.0, 0.9 * amax)
    return zero + t * (Phi - zero)


def init_state(cfg: DMPCConfig, p: PreviewProblem, U=None, V=None, phi=None, theta=None):
    """Initial :class:`DMPCState` from a guess (U (N, 2), V (N,)); default :func:`first_guess`."""
    if U is None or V is None:
        U0, V0 = first_guess(cfg, p)
        U = U0 if U is None else U
        V = V0 if V is None else V
    nb, ns, n = cfg.n_b, cfg.n_s, cfg.n_couple
    lb = -p.weights.gravity + cfg.accel_margin
    V = project_vertical(p.z0[2], V, cfg.dt, lb)
    Phi = _feasible_phi(cfg, p, U[:ns], V[:ns])
    dtype = p.c0.dtype
    phi = jnp.zeros((n, 2), dtype) if phi is None else phi
    theta = jnp.zeros((n,), dtype) if theta is None else theta
    return DMPCState(U[:nb], V[:nb], Phi, V[:ns], phi, theta, jnp.asarray(p.weights.rho, dtype))


def warm_start(cfg: DMPCConfig, p: PreviewProblem, previous: DMPCState, shift: int = 1):
    """Initial state from the previous solution shifted by ``shift`` preview steps.

    Jerks and multipliers move ``shift`` steps earlier and the tail is padded with zeros; the
    slippage copy is pulled back inside the friction cone of the new measured state.
    """

    def sh(x):
        pad = jnp.zeros((shift,) + x.shape[1:], x.dtype)
        return jnp.concatenate([x[shift:], pad], axis=0)

    prev = previous._replace(
        **{f: sh(getattr(previous, f)) for f in DMPCState._fields if f != "rho"}
    )
    lb = -p.weights.gravity + cfg.accel_margin
    Theta = project_vertical(p.z0[2], prev.Theta, cfg.dt, lb)
    V = project_vertical(p.z0[2], prev.V, cfg.dt, lb)
    Phi = _feasible_phi(cfg, p, prev.Phi, V)
    return DMPCState(prev.U, Theta, Phi, V, prev.phi, prev.theta, previous.rho)


# ----------------------------------------------------------------------------- assembly
def assemble(cfg: DMPCConfig, p: PreviewProblem, s: DMPCState):
    """Admissible (U (N, 2), V (N,)) from an iterate: averages on the coupled steps."""
    n = cfg.n_couple
    U_adm = 0.5 * (s.U[:n] + s.Phi[:n])
    V_adm = 0.5 * (s.Theta[:n] + s.V[:n])
    if cfg.n_b >= cfg.n_s:
        U = jnp.concatenate([U_adm, s.U[n:]], axis=0)
        V = jnp.concatenate([V_adm, s.Theta[n:]], axis=0)
    else:
        U = jnp.concatenate([U_adm, s.Phi[n:]], axis=0)
        V = jnp.concatenate([V_adm, s.V[n:]], axis=0)
    V = project_vertical(p.z0[2], V, cfg.dt, -p.weights.gravity + cfg.accel_margin)
    return U, V


@true_float32
def torso_stage(cfg: DMPCConfig, p: PreviewProblem, U, V) -> jnp.ndarray:
    """Problem (11b): W* = argmin_W G^t(U*, V*, W), exact (G^t is quadratic in W)."""
    nt, w, dtype = cfg.n_t, p.weights, p.c0.dtype
    m = condensed_maps(cfg.dt, nt)
    Pp, Pv, Pa = (jnp.asarray(x, dtype) for x in (m.u_pos, m.u_vel, m.u_acc))
    base = 2 * sum(
        w.Omega_w[j] ** 2 * jnp.dot(P.T, P, precision="highest") for j, P in enumerate((Pp, Pv, Pa))
    )
    PaPa = jnp.dot(Pa.T, Pa, precision="highest")
    hess = [base + 2 * w.omega_t * (w.inertia[ax] / w.mass) ** 2 * PaPa for ax in range(2)]
    W0 = jnp.zeros((nt, 2), dtype)
    g = jax.grad(lambda W: obj.G_tipover(cfg, p, U[:nt], V[:nt], W))(W0)
    cols = [spd_solve(hess[ax], -g[:, ax]) for ax in range(2)]
    return jnp.stack(cols, axis=-1)


# ----------------------------------------------------------------------------- the solve
def _finite(*trees) -> jnp.ndarray:
    """True where every floating leaf of ``trees`` is finite (integer and boolean leaves, such
    as iteration counts and flags, cannot hold a NaN and are skipped)."""
    leaves = [
        jnp.all(jnp.isfinite(x))
        for t in trees
        for x in jax.tree.leaves(t)
        if jnp.issubdtype(jnp.result_type(x), jnp.inexact)
    ]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def _residuals(s: DMPCState, n: int):
    ru = _norm(s.Phi[:n] - s.U[:n]) / jnp.maximum(_norm(s.U[:n]), CONSENSUS_FLOOR)
    rv = _norm(s.Theta[:n] - s.V[:n]) / jnp.maximum(_norm(s.V[:n]), CONSENSUS_FLOOR)
    return ru, rv


def _metrics_at(cfg: DMPCConfig, p: PreviewProblem, s: DMPCState, Hz):
    pm = cfg.preview_method
    c_b, z_b = preview_many(((p.c0, s.U), (p.z0, s.Theta)), cfg.dt, pm)
    c_s, z_s = preview_many(((p.c0, s.Phi), (p.z0, s.V)), cfg.dt, pm)
    return preconditioning.build(cfg, p, c_b, z_b, c_s, z_s, s.rho, Hz)


def _iterate(cfg: DMPCConfig, p: PreviewProblem, metrics, s: DMPCState):
    """One iteration of Fig. 4. Returns (new state, per-iteration record, line-search failed)."""
    n, w = cfg.n_couple, p.weights
    lb = -w.gravity + cfg.accel_margin
    proj = lambda V: project_vertical(p.z0[2], V, cfg.dt, lb)  # noqa: E731

    def scaled(direction, two_metric, v):
        # the metric's direction, as the two-metric step where (2) binds (cfg.bound_step)
        def d(gh, gv):
            dh, dv = direction(metrics, gh, gv)
            if cfg.bound_step == "two_metric":
                dh, dv = two_metric(metrics, dh, dv, p.z0[2], v, gv, cfg.dt, lb)
            return dh, dv

        return d

    pc = preconditioning
    bal = lambda m, gU, gT: pc.balance_direction(m, gU, gT, cfg.dt, w.omega_b)  # noqa: E731
    bal_two = functools.partial(pc.balance_two_metric, omega_b=w.omega_b)
    dir_b = scaled(bal, bal_two, s.Theta)
    dir_s = scaled(pc.slippage_direction, pc.slippage_two_metric, s.V)

    def clip_free(v, dv, a0):
        # the segment [v, v + a0 dv] meets (2) nowhere the projector would move it
        acc = vertical_accelerations(p.z0[2], v, cfg.dt)
        dacc = vertical_accelerations(jnp.zeros((), v.dtype), dv, cfg.dt)
        return jnp.all(acc >= lb) & jnp.all(acc + a0 * dacc >= lb)

    def ray_b(dU, dT, alphas):
        dG = obj.G_balance_ray(cfg, p, s.U, s.Theta, dU, dT, alphas)
        e_u, e_v = s.Phi[:n] - s.U[:n], s.Theta[:n] - s.V[:n]
        dC = _consensus_ray(cfg, e_u, e_v, -dU[:n], dT[:n], s.phi, s.theta, s.rho, alphas)
        return dG + dC, dG

    fb = lambda U, T: J_balance(cfg, p, U, T, s.phi, s.theta, s.Phi, s.V, s.rho)  # noqa: E731
    sb = _projected_step(fb, (s.U, s.Theta), dir_b, proj, cfg, ray=ray_b, clip_free=clip_free)
    U, Theta = sb.x
    # ADMM runs the subproblems Gauss-Seidel; the paper's scheme runs them in parallel.
    U_c, T_c = (U, Theta) if cfg.scheme == "admm" else (s.U, s.Theta)
    if cfg.scheme == "admm" and cfg.admm_relaxation != 1.0:
        # Over-relaxation (Boyd et al. 2011, sec. 3.4.3) of the copies the slippage block sees.
        a = cfg.admm_relaxation
        U_c = U_c.at[:n].set(a * U[:n] + (1 - a) * s.Phi[:n])
        T_c = T_c.at[:n].set(a * Theta[:n] + (1 - a) * s.V[:n])

    fs = lambda F, V: J_slippage(cfg, p, F, V, s.phi, s.theta, U_c, T_c, s.rho)  # noqa: E731
    pm = cfg.preview_method
    c_now, z_now = preview_many(((p.c0, s.Phi), (p.z0, s.V)), cfg.dt, pm)

    def cap(dP, dV):
        # Largest step inside the friction cone along the (unprojected) scaled direction.
        dc, dz = preview_many(((jnp.zeros_like(p.c0), dP), (jnp.zeros_like(p.z0), dV)), cfg.dt, pm)
        limit = obj.cone_step_limit(c_now.acc, dc.acc, z_now.acc, dz.acc, w.mu, w.gravity)
        return CONE_STEP_FRACTION * limit

    def ray_s(dP, dV, alphas):
        dG = obj.G_slippage_ray(cfg, p, s.Phi, s.V, dP, dV, alphas)
        e_u, e_v = s.Phi[:n] - U_c[:n], T_c[:n] - s.V[:n]
        dC = _consensus_ray(cfg, e_u, e_v, dP[:n], -dV[:n], s.phi, s.theta, s.rho, alphas)
        return dG + dC, dG

    ss = _projected_step(fs, (s.Phi, s.V), dir_s, proj, cfg, cap, ray=ray_s, clip_free=clip_free)
    Phi, V = ss.x

    rho = s.rho
    if cfg.scheme == "admm":
        phi = s.phi + s.rho * (Phi[:n] - U_c[:n])
        theta = s.theta + s.rho * (T_c[:n] - V[:n])
        # Residual balancing (Boyd et al. 2011, sec. 3.4.1): keep primal and dual residuals
        # within a factor ADMM_BALANCE of each other.
        r_pri = _norm(Phi[:n] - U[:n], Theta[:n] - V[:n])
        r_dual = s.rho * _norm(Phi[:n] - s.Phi[:n], V[:n] - s.V[:n])
        if cfg.admm_adaptive:
            rho = jnp.where(
                r_pri > ADMM_BALANCE * r_dual,
                rho * ADMM_FACTOR,
                jnp.where(r_dual > ADMM_BALANCE * r_pri, rho / ADMM_FACTOR, rho),
            )
    else:
        k = cfg.dual_step
        phi = s.phi + k * jnp.dot(metrics.S_phi, Phi[:n] - U[:n], precision="highest")
        theta = s.theta + k * jnp.dot(metrics.S_theta, Theta[:n] - V[:n], precision="highest")
    new = DMPCState(U, Theta, Phi, V, phi, theta, rho)
    ru, rv = _residuals(new, n)
    rec = IterationLog(
        sb.J, ss.J, sb.G, ss.G, ru, rv, sb.alpha, ss.alpha, sb.evals, ss.evals, sb.stat, ss.stat
    )
    return new, rec, sb.failed | ss.failed, (sb.flat, ss.flat)


@true_float32
def solve(
    cfg: DMPCConfig, p: PreviewProblem, init: DMPCState | None = None, active=None
) -> DMPCSolution:
    """Solve (11a) by dual decomposition, then (11b). Pure, jit-able (``cfg`` static), vmap-able.

    Args:
      cfg: static :class:`DMPCConfig`.
      p: the :class:`PreviewProblem` (one instance; vmap for batches).
      init: optional initial :class:`DMPCState` (e.g. from :func:`warm_start`); default the
        linear-MPC first guess.
      active: optional boolean scalar; False runs no iteration (the result is the initial
        state's plan, ``iterations`` 0, not converged), so that under ``vmap`` an instance
        whose plan is not wanted (the closed loop's fallen robot) does not hold the batch's
        ``while_loop``. None: True.
    """
    dtype = p.c0.dtype
    s0 = init_state(cfg, p) if init is None else init

    def body(metrics, carry):
        s, done, k, failed, it = carry
        new, rec, ls_fail, (flat_b, flat_s) = _iterate(cfg, p, metrics, s)
        frozen = done | (it >= cfg.max_iter)  # the last block may overrun max_iter
        change = _norm(new.U - s.U, new.Theta - s.Theta, new.Phi - s.Phi, new.V - s.V) / (
            jnp.maximum(_norm(new.U, new.Theta, new.Phi, new.V), CONSENSUS_FLOOR)
        )
        new = jax.tree.map(lambda a, b: jnp.where(frozen, a, b), s, new)
        failed = failed | (ls_fail & ~frozen)
        conv = (
            (rec.res_u < cfg.tol_consensus)
            & (rec.res_v < cfg.tol_consensus)
            & ((rec.stat_b < cfg.tol_stationarity) | flat_b)
            & ((rec.stat_s < cfg.tol_stationarity) | flat_s)
            & ((change < cfg.tol_stationarity) | (flat_b & flat_s))
        )
        k = jnp.where(frozen, k, k + 1)
        return (new, done | (conv & ~frozen), k, failed, it + 1), rec

    def block(length, at=None):
        # The metrics are refreshed at the start of every block (the first ones of
        # ``metric_first_blocks``' lengths, each starting at its ``at``, the others of
        # ``metric_period``); blocks stop once every instance (of a vmapped batch too) has
        # converged.
        def run(carry):
            inner, logbuf, b = carry
            metrics = _metrics_at(cfg, p, inner[0], Hz)
            inner, rec = jax.lax.scan(lambda c, _: body(metrics, c), inner, None, length=length)
            start = starts[-1] + (b - n_first) * period if at is None else at
            logbuf = jax.tree.map(
                lambda buf, r: jax.lax.dynamic_update_slice_in_dim(buf, r, start, axis=0),
                logbuf,
                rec,
            )
            return inner, logbuf, b + 1

        return run

    def more(carry):
        inner, _, b = carry
        return (~inner[1]) & (b < n_blocks)

    period = cfg.metric_period
    # the first blocks that start before max_iter, then enough of the period to reach it
    starts = cfg.metric_blocks_start
    n_blocks = int(blocks_for(cfg, cfg.max_iter))
    first = cfg.metric_first_blocks[:n_blocks]
    n_first = len(first)
    Hz = preconditioning.height_tracking_hessian(cfg, p)
    skip = jnp.asarray(False) if active is None else ~jnp.asarray(active, bool)
    carry0 = (s0, skip, jnp.int32(0), jnp.asarray(False), jnp.int32(0))
    zero = jnp.zeros((int(block_end(cfg, cfg.max_iter)),), dtype)
    logbuf0 = IterationLog(
        *(
            zero if f not in ("ls_b", "ls_s") else zero.astype(jnp.int32)
            for f in IterationLog._fields
        )
    )
    loop = (carry0, logbuf0, jnp.int32(0))
    for i, length in enumerate(first):
        # each first block alone (a loop of at most one trip: none where every instance is
        # skipped or has converged), then the others
        loop = jax.lax.while_loop(
            lambda c, i=i: more(c) & (c[2] <= i), block(length, starts[i]), loop
        )
    if n_blocks > n_first:  # (else the first blocks reach max_iter)
        loop = jax.lax.while_loop(more, block(period), loop)
    (s, done, k, ls_failed, _), log, _ = loop
    log = jax.tree.map(lambda x: x[: cfg.max_iter], log)
    # Freeze the log after convergence so that it reads as the converged iterate.
    idx = jnp.arange(cfg.max_iter)
    last = jnp.maximum(k - 1, 0)
    log = jax.tree.map(lambda x: jnp.where(idx < k, x, x[last]), log)
    return finish(cfg, p, s0, s, done, k, ls_failed, skip, log)


@true_float32
def finish(cfg: DMPCConfig, p: PreviewProblem, s0, s, done, k, ls_failed, skip, log):
    """The end of :func:`solve` after its iterations (shared with :mod:`jaxdmpc.fused`).

    From the initial state ``s0`` and the final one ``s`` (``done``: converged, ``k``: the
    iterations, ``ls_failed``, ``skip``: no iteration was wanted): the admissible (U, V), the
    first-guess fallback where anything is non-finite, the torso stage (11b), the costs and
    the flags. ``log`` is passed through (None from the fused kernel).
    """
    w = p.weights
    U, V = assemble(cfg, p, s)
    U0, V0 = assemble(cfg, p, s0)
    # A non-finite first guess (a NaN measured state, or warm start) falls back to zero jerks
    # (and torso, below). Not to the linear-MPC guess: NaN too for a NaN state, and under
    # vmap a lax.cond would compute it on every warm-started solve.
    guess_ok = _finite(U0, V0)
    U0, V0 = (jnp.where(guess_ok, x, jnp.zeros_like(x)) for x in (U0, V0))
    # the whole final state (multipliers too: a NaN there leaves U, V finite but the
    # iteration broken) and the problem's inputs (a NaN mu would read as "outside the cone")
    finite = _finite(U, V, s) & _finite(p)
    U = jnp.where(finite, U, U0)
    V = jnp.where(finite, V, V0)
    W = torso_stage(cfg, p, U, V)
    cost = obj.cost_11a(cfg, p, U, V)
    cost_t = obj.G_tipover(cfg, p, U[: cfg.n_t], V[: cfg.n_t], W)
    ns = cfg.n_s
    c_s, z_s = preview_many(((p.c0, U[:ns]), (p.z0, V[:ns])), cfg.dt, cfg.preview_method)
    outside = ~jnp.all(obj.in_cone(c_s.acc, z_s.acc, w.mu, w.gravity))
    measured_out = ~obj.in_cone(p.c0[2][None], p.z0[2][None], w.mu, w.gravity)[0]
    # An infinite cost outside the cone is reported as outside_cone, not as a NaN.
    nonfinite = (~finite) | (~jnp.isfinite(cost) & ~outside) | ~jnp.all(jnp.isfinite(W))
    W = jnp.where(_finite(W), W, jnp.zeros_like(W))
    flags = DMPCFlags(done & ~skip, measured_out, nonfinite, ls_failed, outside)
    return DMPCSolution(U, V, W, cost, cost_t, k, s, log, flags)


@functools.partial(jax.jit, static_argnums=0)
def solve_jit(cfg: DMPCConfig, p: PreviewProblem, init: DMPCState | None = None):
    """``jax.jit(solve)`` with the config static."""
    return solve(cfg, p, init)


def constraint_violation(cfg: DMPCConfig, p: PreviewProblem, V) -> jnp.ndarray:
    """Max violation of constraint (2) by V over its length (0 when satisfied)."""
    return vertical_violation(p.z0[2], V, cfg.dt, -p.weights.gravity + cfg.accel_margin)
