"""The CPU guard against the batched-LAPACK deadlock: chunked vmap equals vmap, under a timeout."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdmpc as jd
from jaxdmpc.batching import CPU_CHUNK, chunked_vmap
from jaxdmpc.benchmarks.states import random_pushed_problems


def test_chunked_vmap_pads_and_matches_vmap():
    f = lambda x: jnp.linalg.cholesky(x @ x.T + 3 * jnp.eye(3))  # noqa: E731
    xs = jnp.asarray(np.random.default_rng(0).normal(size=(21, 3, 3)), jnp.float32)
    np.testing.assert_allclose(jax.jit(chunked_vmap(f, 8))(xs), jax.vmap(f)(xs), rtol=1e-6)


@pytest.mark.timeout(300)
def test_batch_of_64_dmpc_solves_completes_on_cpu():
    """64 > CPU_CHUNK solves (the size at which the unguarded vmap hung) finish in time."""
    cfg = jd.DMPCConfig(max_iter=6)
    batch = random_pushed_problems(cfg, 64)
    U = jax.jit(chunked_vmap(lambda p: jd.solve(cfg, p).U, CPU_CHUNK))(batch)
    assert U.shape == (64, cfg.n_preview, 2) and bool(jnp.all(jnp.isfinite(U)))
    one = jd.solve_jit(cfg, jax.tree.map(lambda x: x[37], batch)).U
    np.testing.assert_allclose(U[37], one, rtol=1e-3, atol=1e-3)
