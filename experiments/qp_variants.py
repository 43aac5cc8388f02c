"""Two candidate solvers for the whole-body QP, timed against qpax by profile_closed_loop.py.

Reproduces no paper figure; issue 5's question "which QP solver is fastest on the GPU".
Both solve ``min ½xᵀQx + cᵀx  s.t.  Ax = b, Gx <= h`` (qpax's form, :class:`jaxdmpc.wbc.QP`):

* :func:`jaxdmpc.ipqp.solve_qp`: the equalities eliminated once (QR of Aᵀ), then a Mehrotra
  predictor-corrector interior point on the reduced inequality-only QP: one Cholesky of
  n - m rows a iteration (qpax: two, of n and m rows, and an m-column solve). Adopted: it
  now lives in :mod:`jaxdmpc.ipqp` (``WBCConfig(solver="nullspace")``), imported here.
* :func:`admm`: OSQP-style ADMM in the constraint space: one factorisation a QP, then each
  iteration one matrix-vector product of the constraint count; warm-startable. Now in
  :mod:`jaxdmpc.admmqp` (``WBCConfig(solver="admm")``), wrapped here.
"""

from __future__ import annotations

from jaxdmpc import admmqp
from jaxdmpc.ipqp import solve_qp as nullspace_ip

__all__ = ["admm", "nullspace_ip"]


def admm(Q, c, A, b, G, h, iters: int = 50, rho: float = 0.1, alpha: float = 1.6, warm=None):
    """(x, z, y) after ``iters`` OSQP iterations on ``[A; G]``
    (:func:`jaxdmpc.admmqp.solve_stacked`, one row per constraint: the form the library's
    ``WBCConfig(solver="admm")`` used before it moved to ``wbc.admm_form``); ``warm`` =
    (z, y) of a previous solve."""
    r = admmqp.solve_stacked(Q, c, A, b, G, h, iters=iters, rho=rho, alpha=alpha, warm=warm)
    return r.x, r.z, r.y
