"""The CasADi + IPOPT reference of problem (11a) against the JAX centralized Newton solve.

Both sides run in float64 (``jax.enable_x64(True)`` per test): the optima agree to ~1e-15
relative where constraint (2) is inactive and ~3e-9 where it binds (IPOPT's barrier), which
float32 rounding of the references (~1e-7) would hide. States: the nominal
walking state and lateral pushes of 0.3 and 0.6 m/s on the CoM velocity.
"""

from __future__ import annotations

import subprocess
import sys

# casadi is in the test extra: a plain import, so that a broken install fails these tests
# instead of skipping the IPOPT reference silently
import casadi
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdmpc
from jaxdmpc import centralized
from jaxdmpc import objectives as obj
from jaxdmpc.benchmarks.states import bound_active_problems
from jaxdmpc.casadi_reference import IpoptReference

CENTRAL_TOL = 1e-12
"""Relative gap between IPOPT's objective and the centralized Newton optimum's where (2)
is inactive (measured <= 1.3e-15 on the three pushes, 2026-12-18): far below the ~1e-7 a
float32 side would show."""
CENTRAL_ACTIVE_TOL = 3e-8
"""The same where (2) binds (measured 1.5e-9 falling, 3.2e-9 dropping): IPOPT's barrier
approaches the active bound to its tolerance (1e-8) only; ten times the worst measured."""
OBJECTIVE_TOL = 1e-10
"""Relative gap between IPOPT's objective and cost_11a at IPOPT's (U, V) (measured
<= 1.5e-15: the same function at the same point, the states differing by the dynamics
residual only; a wrong weight or a missing term shows at 1e-3 and above)."""
WARM_TOL = 1e-12
"""Relative gap between a cold and a multiplier-warm-started solve of the same problem
(measured 3.8e-16: the same optimum, reached from elsewhere)."""
PUSHES = (0.0, 0.3, 0.6)  # m/s, added to the lateral CoM velocity

CFG = jaxdmpc.DMPCConfig()


def _problem(push: float):
    """The walking state with a lateral push; call inside ``jax.enable_x64(True)``."""
    N, dt = CFG.n_preview, CFG.dt
    i = np.arange(1, N + 1)
    zmp_ref = np.stack([0.02 * i * dt / 0.8 * 3, np.where(i <= 20, 0.0, 0.068)], axis=1)
    c0 = [[0.0, 0.0], [0.1, 0.05 + push], [0.0, 0.0]]
    return jaxdmpc.make_problem(
        CFG,
        c0,
        [0.53, 0.0, 0.0],
        zmp_ref,
        dtype=jnp.float64,
        weights=jaxdmpc.default_weights(jnp.float64),
    )


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


@pytest.fixture(scope="module")
def reference() -> IpoptReference:
    return IpoptReference(CFG)


@pytest.mark.parametrize("push", PUSHES)
def test_matches_centralized(reference, push):
    with jax.enable_x64(True):
        p = _problem(push)
        res = reference.solve(p)
        cen = centralized.solve_jit(CFG, p, "11a", 200)
        assert res.status == "Solve_Succeeded" and bool(cen.converged)
        assert cen.U.dtype == jnp.float64 and cen.V.dtype == jnp.float64
        assert _rel(res.cost, float(cen.cost)) <= CENTRAL_TOL, (res.cost, float(cen.cost))


@pytest.mark.parametrize("name", ["falling", "dropping"])
def test_matches_centralized_with_constraint_2_active(reference, name):
    """The centralized projected Newton reaches IPOPT's optimum where (2) binds (a Newton step
    projected in the acceleration metric stalled there 4 % above it after 1000 iterations)."""
    with jax.enable_x64(True):
        p = bound_active_problems(CFG, jnp.float64)[name]
        res = reference.solve(p)
        cen = centralized.solve_jit(CFG, p, "11a", 200)
        assert res.status == "Solve_Succeeded" and bool(cen.converged)
        acc = jaxdmpc.constraints.vertical_accelerations(p.z0[2], cen.V, CFG.dt)
        lb = -float(p.weights.gravity) + CFG.accel_margin
        assert float(jnp.min(acc)) <= lb + 1e-6  # the bound is active at the optimum
        gap = _rel(res.cost, float(cen.cost))
        assert gap <= CENTRAL_ACTIVE_TOL, (res.cost, float(cen.cost))


@pytest.mark.parametrize("push", PUSHES)
def test_objective_is_cost_11a(reference, push):
    with jax.enable_x64(True):
        res = reference.solve(_problem(push))
    assert np.isfinite(res.cost_jax)
    assert _rel(res.cost, res.cost_jax) <= OBJECTIVE_TOL


@pytest.mark.parametrize("push", PUSHES)
def test_constraints_hold(reference, push):
    with jax.enable_x64(True):
        p = _problem(push)
        res = reference.solve(p)
        V = jnp.asarray(res.V)
        assert bool(obj.vertical_feasible(CFG, p, V))  # constraint (2), steps 1..N
        ns = CFG.n_s
        c = jaxdmpc.preview.preview(p.c0, jnp.asarray(res.U[:ns]), CFG.dt)
        z = jaxdmpc.preview.preview(p.z0, V[:ns], CFG.dt)
        w = p.weights
        assert bool(jnp.all(obj.in_cone(c.acc, z.acc, w.mu, w.gravity)))  # domain of (6)


def test_nlp_built_once(reference, monkeypatch):

    solver = reference._solver

    def no_rebuild(*args, **kwargs):
        raise AssertionError("IpoptReference.solve rebuilt the NLP")

    monkeypatch.setattr(casadi, "nlpsol", no_rebuild)
    with jax.enable_x64(True):
        a = reference.solve(_problem(0.0))
        b = reference.solve(_problem(0.6))
    assert reference._solver is solver
    assert a.status == b.status == "Solve_Succeeded"
    assert np.max(np.abs(a.U - b.U)) > 1e-2  # m/s^3: a 0.6 m/s push changes the plan
    assert _rel(a.cost, b.cost) > 1e-2


def test_warm_start_and_init_reach_the_same_optimum(reference):
    warm = IpoptReference(CFG, warm_start=True)
    with jax.enable_x64(True):
        p = _problem(0.3)
        cold = reference.solve(p)
        warm.solve(_problem(0.0))  # multipliers of a neighbouring state
        res = warm.solve(p, init=cold)
    assert res.status == "Solve_Succeeded"
    assert _rel(res.cost, cold.cost) <= WARM_TOL


def test_missing_casadi_names_the_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "casadi", None)  # makes `import casadi` raise
    with pytest.raises(jaxdmpc.JaxdmpcError, match=r"pip install jaxdmpc\[bench\]"):
        IpoptReference(CFG)


def test_importing_the_module_does_not_import_casadi():
    code = "import sys, jaxdmpc.casadi_reference; sys.exit('casadi' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0
