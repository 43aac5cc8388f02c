"""Small dense SPD linear algebra in plain XLA operations (no LAPACK custom calls).

Batched LAPACK calls (Cholesky, triangular solves) inside ``jax.vmap`` deadlock at random on
the 2-core CPU machines with jaxlib 0.10.2, also in chunks of 16 (measured: a benchmark of
chunked DMPC solves hung, every thread waiting). The DMPC only needs inverses of SPD matrices
of 10-40 rows, once per metric refresh, so they are computed here by the sweep operator
(Gauss-Jordan elimination on the diagonal pivots, Goodnight 1979): n rank-one updates in a
``lax.fori_loop``, each an elementwise operation that vmaps into one batched kernel on any
backend. For an SPD matrix every pivot is positive, so no pivoting is needed; a Tikhonov jitter
(``JITTER`` times the mean diagonal) keeps them away from zero in float32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

JITTER = 1e-7  # relative to the mean diagonal


def spd_inverse(M: jnp.ndarray, jitter: float = JITTER) -> jnp.ndarray:
    """Inverse of a symmetric positive definite matrix, shape=(n, n), by sweeping every pivot."""
    n = M.shape[-1]
    M = 0.5 * (M + M.T)
    M = M + jitter * jnp.trace(M) / n * jnp.eye(n, dtype=M.dtype)

    def sweep(k, A):
        p = A[k, k]
        col = A[:, k]
        row = A[k, :]
        A = A - jnp.outer(col, row) / p
        A = A.at[k, :].set(row / p).at[:, k].set(col / p)
        return A.at[k, k].set(-1.0 / p)

    # After sweeping all pivots the matrix holds -M^-1.
    return -jax.lax.fori_loop(0, n, sweep, M)


def spd_solve(M: jnp.ndarray, b: jnp.ndarray, jitter: float = JITTER) -> jnp.ndarray:
    """M^-1 b for SPD M, shape=(n, n), b shape=(n,) or (n, k)."""
    return jnp.dot(spd_inverse(M, jitter), b, precision="highest")
