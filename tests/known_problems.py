"""Known problem instances shared by the tests (one place, STYLE.md point 8)."""

import numpy as np

from jaxdmpc import wbc
from jaxdmpc.benchmarks.states import PUSHES, walking_problem, walking_reference

__all__ = ["PUSHES", "random_qp", "walking_problem", "walking_reference"]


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
