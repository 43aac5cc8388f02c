r"""A CasADi + IPOPT reference solver of problem (11a), for checking and timing the DMPC.

The same problem as :func:`jaxdmpc.objectives.cost_11a`, written the way a careful CasADi
user would: sparse multiple shooting (SX expressions, ``nlpsol("ipopt")``, exact Hessian).
Decision variables, with N = max(n_b, n_s):

* states x_i = (c_x, c'_x, c''_x, c_y, c'_y, c''_y, z, z', z'') at steps i = 0..N (m, m/s,
  m/s^2);
* jerks (u_i, v_i) = (u_x, u_y, v) at steps i = 0..N-1 (m/s^3).

Constraints:

* x_0 = the measured state (c0, z0);
* x_{i+1} = A x_i + B (u_i, v_i) per axis, the constant-jerk triple integrator of
  section III.B (:func:`jaxdmpc.preview.integrator`);
* constraint (2), z''_i >= -g + accel_margin for i = 1..N, as a bound on the state variable
  (so every IPOPT iterate keeps g + z''_i > 0);
* ||c''_i||^2 <= (1 - 1e-9) mu^2 (g + z''_i)^2 for i = 1..n_s, which keeps the argument of the
  barrier (6) positive at the optimum (IPOPT cuts back a step whose barrier is undefined).

Objective (11a) = G^b_{n_b} + G^s_{n_s} of (9):

  omega_b sum_{i=1}^{n_b} ||(g + z''_i)(p^r_i - c_i) + z_i c''_i||^2
  + omega_u sum_{i=0}^{n_b-1} ||u_i||^2 + sum_{i=1}^{n_b} ||Omega_z (zhat_i - z^r_i)||^2
  + omega_s sum_{i=1}^{n_s} -log(1 - ||c''_i||^2 / (mu^2 (g + z''_i)^2))
  + omega_v sum_{i=0}^{n_s-1} v_i^2.

The NLP is built once per :class:`~jaxdmpc.problem.DMPCConfig`; the measured state, the
references, the weights, mu and g are CasADi parameters (and the bound of (2) a numeric
bound), so a new state only re-runs IPOPT. That is what makes timings comparable with the
jitted DMPC. casadi is imported when an :class:`IpoptReference` is made, never by
``import jaxdmpc`` (install it with ``pip install jaxdmpc[bench]``).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import objectives as obj
from .dual_decomposition import _feasible_phi, first_guess
from .errors import JaxdmpcError
from .preview import integrator
from .problem import DMPCConfig, PreviewProblem

CONE_SHRINK = 1e-9
"""The friction-cone inequality is ||c''||^2 <= (1 - CONE_SHRINK) mu^2 (g + z'')^2."""

_NX = 9  # (c_x, c'_x, c''_x, c_y, c'_y, c''_y, z, z', z'')
_NU = 3  # (u_x, u_y, v)


class IpoptResult(NamedTuple):
    """One IPOPT solve of problem (11a).

    Attributes:
      U: shape=(N, 2), float64 numpy, horizontal CoM jerks, m/s^3.
      V: shape=(N,), float64 numpy, vertical CoM jerks, m/s^3.
      cost: IPOPT's objective value at the solution.
      cost_jax: ``objectives.cost_11a(cfg, p, U, V)`` in float64 (same point, JAX code).
      iterations: IPOPT iterations.
      status: IPOPT return status (``"Solve_Succeeded"``, ``"Maximum_Iterations_Exceeded"``,
        ...).
      solve_time_s: wall time of the IPOPT call alone, s.
    """

    U: np.ndarray
    V: np.ndarray
    cost: float
    cost_jax: float
    iterations: int
    status: str
    solve_time_s: float


def _import_casadi():
    try:
        import casadi
    except ImportError as e:
        raise JaxdmpcError(
            "the CasADi reference solver needs casadi, which is not installed: "
            "pip install jaxdmpc[bench]"
        ) from e
    return casadi


def _to_f64(p: PreviewProblem) -> PreviewProblem:
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x, np.float64)), p)


def _guess(cfg: DMPCConfig, p: PreviewProblem):
    """The DMPC's first guess, with its first n_s steps pulled inside the friction cone."""
    U, V = first_guess(cfg, p)
    U = U.at[: cfg.n_s].set(_feasible_phi(cfg, p, U[: cfg.n_s], V[: cfg.n_s]))
    return U, V


_guess_jit = jax.jit(_guess, static_argnums=0)
_cost_jit = jax.jit(obj.cost_11a, static_argnums=0)


class IpoptReference:
    """Problem (11a) as a CasADi NLP solved by IPOPT (MUMPS, exact Hessian).

    Args:
      cfg: the static settings; the NLP is built once for them.
      tol: IPOPT's ``tol``.
      print_level: IPOPT's ``print_level`` (0: silent).
      warm_start: start each solve from the previous solve's multipliers
        (``warm_start_init_point``); the primal guess is still ``init`` or the first guess.
    """

    def __init__(
        self,
        cfg: DMPCConfig,
        *,
        tol: float = 1e-8,
        print_level: int = 0,
        warm_start: bool = False,
    ):
        ca = _import_casadi()
        self.cfg = cfg
        self.warm_start = warm_start
        N, nb, ns = cfg.n_preview, cfg.n_b, cfg.n_s
        A, B = integrator(cfg.dt)
        A9 = np.kron(np.eye(3), A)
        B9 = np.kron(np.eye(3), B[:, None])

        X = ca.SX.sym("x", _NX, N + 1)
        J = ca.SX.sym("u", _NU, N)
        x0 = ca.SX.sym("x0", _NX)
        zmp_ref = ca.SX.sym("zmp_ref", 2, N)
        z_ref = ca.SX.sym("z_ref", 3, N)
        om_b, om_s, om_u, om_v, mu, g = (
            ca.SX.sym(n) for n in ("om_b", "om_s", "om_u", "om_v", "mu", "g")
        )
        Om_z = ca.SX.sym("Omega_z", 3)

        # Steps 1..n as row vectors (column i-1 of the references is step i).
        def rows(n):
            Xn = X[:, 1 : n + 1]
            return Xn[[0, 3], :], Xn[[2, 5], :], Xn[6, :], Xn[6:9, :]

        c, c_acc, z, zs = rows(nb)
        s = g + zs[2, :]
        res = ca.repmat(s, 2, 1) * (zmp_ref[:, :nb] - c) + ca.repmat(z, 2, 1) * c_acc
        H_z = ca.sumsqr(ca.repmat(Om_z, 1, nb) * (zs - z_ref[:, :nb]))
        G_b = om_b * ca.sumsqr(res) + om_u * ca.sumsqr(J[0:2, :nb]) + H_z

        _, c_acc_s, _, zs_s = rows(ns)
        s_s = g + zs_s[2, :]
        ft2 = ca.sum1(c_acc_s**2)
        fn2 = mu**2 * s_s**2
        G_s = om_s * ca.sum2(-ca.log1p(-ft2 / fn2)) + om_v * ca.sumsqr(J[2, :ns])

        dyn = X[:, 1:] - (ca.mtimes(A9, X[:, :N]) + ca.mtimes(B9, J))
        cone = ft2 - (1.0 - CONE_SHRINK) * fn2
        constraints = ca.vertcat(X[:, 0] - x0, ca.vec(dyn), cone.T)
        n_eq = _NX * (N + 1)

        w = ca.vertcat(ca.vec(X), ca.vec(J))
        par = ca.vertcat(x0, ca.vec(zmp_ref), ca.vec(z_ref), om_b, om_s, om_u, om_v, Om_z, mu, g)
        nlp = {"x": w, "p": par, "f": G_b + G_s, "g": constraints}
        ipopt = {
            "tol": tol,
            "print_level": print_level,
            "sb": "yes",
            "linear_solver": "mumps",
            "hessian_approximation": "exact",
        }
        if warm_start:
            ipopt.update(
                warm_start_init_point="yes",
                warm_start_bound_push=1e-9,
                warm_start_mult_bound_push=1e-9,
            )
        # Trial points outside the friction cone evaluate to NaN and IPOPT cuts the step back;
        # that is expected, so CasADi's warning about it is silenced.
        opts = {"print_time": False, "show_eval_warnings": False, "ipopt": ipopt}
        self._solver = ca.nlpsol("ipopt_11a", "ipopt", nlp, opts)
        self._lbg = np.concatenate([np.zeros(n_eq), np.full(ns, -np.inf)])
        self._ubg = np.zeros(n_eq + ns)
        self._n_state = _NX * (N + 1)
        self._n_w = self._n_state + _NU * N
        self._multipliers = None

    def _simulate(self, p: PreviewProblem, U: np.ndarray, V: np.ndarray) -> np.ndarray:
        """States (9, N+1) from the measured state under the jerks (the decision layout)."""
        A, B = integrator(self.cfg.dt)
        N = self.cfg.n_preview
        c0, z0 = np.asarray(p.c0, np.float64), np.asarray(p.z0, np.float64)
        X = np.empty((_NX, N + 1))
        X[:, 0] = np.concatenate([c0[:, 0], c0[:, 1], z0])
        J = np.stack([U[:, 0], U[:, 1], V])
        for i in range(N):
            for k in range(3):
                X[3 * k : 3 * k + 3, i + 1] = A @ X[3 * k : 3 * k + 3, i] + B * J[k, i]
        return X

    def solve(self, problem: PreviewProblem, init=None) -> IpoptResult:
        """Solve (11a) for one measured instance.

        Args:
          problem: the instance (any float dtype; everything is done in float64).
          init: a primal guess ``(U (N, 2), V (N,))`` (e.g. a previous :class:`IpoptResult`);
            default: the DMPC's first guess, made feasible for the friction cone.
        """
        cfg, N = self.cfg, self.cfg.n_preview
        with jax.enable_x64(True):
            p = _to_f64(problem)
            if init is None:
                U0, V0 = _guess_jit(cfg, p)
            else:
                U0, V0 = init[0], init[1]
            U0 = np.asarray(U0, np.float64).reshape(N, 2)
            V0 = np.asarray(V0, np.float64).reshape(N)
            X0 = self._simulate(p, U0, V0)
            w0 = np.concatenate(
                [X0.ravel(order="F"), np.stack([U0[:, 0], U0[:, 1], V0]).ravel(order="F")]
            )
            wt = p.weights
            g = float(wt.gravity)
            par = np.concatenate(
                [
                    X0[:, 0],
                    np.asarray(p.zmp_ref).ravel(),  # (N, 2) row-major = vec of (2, N)
                    np.asarray(p.z_ref).ravel(),
                    [float(wt.omega_b), float(wt.omega_s), float(wt.omega_u), float(wt.omega_v)],
                    np.asarray(wt.Omega_z),
                    [float(wt.mu), g],
                ]
            )
            lbx = np.full(self._n_w, -np.inf)
            lbx[_NX + 8 : self._n_state : _NX] = -g + cfg.accel_margin  # z''_i, i = 1..N
            args = dict(x0=w0, p=par, lbx=lbx, ubx=np.inf, lbg=self._lbg, ubg=self._ubg)
            if self.warm_start and self._multipliers is not None:
                args["lam_x0"], args["lam_g0"] = self._multipliers

            t0 = time.perf_counter()
            sol = self._solver(**args)
            solve_time = time.perf_counter() - t0

            stats = self._solver.stats()
            self._multipliers = (np.asarray(sol["lam_x"]), np.asarray(sol["lam_g"]))
            wopt = np.asarray(sol["x"]).ravel()
            Jopt = wopt[self._n_state :].reshape(N, _NU)
            U, V = Jopt[:, :2].copy(), Jopt[:, 2].copy()
            cost_jax = float(_cost_jit(cfg, p, jnp.asarray(U), jnp.asarray(V)))
        return IpoptResult(
            U=U,
            V=V,
            cost=float(sol["f"]),
            cost_jax=cost_jax,
            iterations=int(stats["iter_count"]),
            status=str(stats["return_status"]),
            solve_time_s=solve_time,
        )
