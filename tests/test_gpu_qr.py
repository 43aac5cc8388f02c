"""The batched Householder QR kernel (jaxdmpc.gpu_qr) against the XLA reflections it
replaces on a GPU (linalg.householder_qr), in Pallas' interpreter, and its dispatch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_gpu_inverse import _lower_for_h100

from jaxdmpc import gpu_qr, ipqp, linalg

# The kernel runs the XLA loop's algorithm in another order of float32 operations (sums in
# registers, its WY products as tile products). Measured on these shapes, relative to
# max(1, |A|_inf): Q within 3.6e-7 of the XLA path's, R within 5.7e-6, |QR - A| 3.8e-6,
# |QᵀQ - I| 8.3e-7. 1e-4 leaves a margin of 17 over the largest, and still fails a sign or a
# reflector out of place (those move entries by O(1)).
QR_TOL = 1e-4
SHAPES = [(74, 18), (20, 5), (40, 12), (16, 16), (128, 32), (3, 1)]


@pytest.mark.timeout(600)
@pytest.mark.parametrize("n, m", SHAPES)
def test_kernel_is_the_xla_reflections(n, m):
    rng = np.random.default_rng(n + m)
    A = jnp.asarray(rng.standard_normal((3, n, m)), jnp.float32)
    if m > 2:
        A = A.at[1, :, 2].set(0.0)  # a zero column: tau = 0, the identity as its reflection
    Q, R = gpu_qr.batched_householder_qr(A, interpret=True)
    Qx, Rx = jax.vmap(linalg.householder_qr)(A)
    scale = max(1.0, float(jnp.max(jnp.abs(A))))
    assert Q.shape == (3, n, n) and R.shape == (3, n, m)
    assert float(jnp.max(jnp.abs(Q - Qx))) < QR_TOL
    assert float(jnp.max(jnp.abs(R - Rx))) < QR_TOL * scale
    assert float(jnp.max(jnp.abs(jnp.einsum("bij,bjk->bik", Q, R) - A))) < QR_TOL * scale
    assert float(jnp.max(jnp.abs(jnp.einsum("bji,bjk->bik", Q, Q) - jnp.eye(n)[None]))) < QR_TOL
    assert not np.any(np.tril(np.asarray(R), -1))  # upper triangular, exactly


def test_bad_shapes_are_named():
    for shape in [(2, 10, 11), (2, 129, 4), (2, 64, 33), (10, 4)]:
        with pytest.raises(ValueError, match=r"A shape=.*allowed"):
            gpu_qr.batched_householder_qr(jnp.zeros(shape), interpret=True)


def test_dispatch_by_the_environment(monkeypatch):
    """Lowered for CUDA, a vmapped householder_qr (the whole-body QP's 74 x 18) is one
    Triton program a matrix by default and the XLA loop with ``JAXDMPC_GPU_QR=xla``; on the
    CPU the XLA loop either way, its results bit for bit the same; a bad value is named."""
    A = jnp.asarray(np.random.default_rng(0).standard_normal((4, 74, 18)), jnp.float32)

    def fn():  # a new jit each time: the variable is read when a program is traced
        return jax.jit(jax.vmap(linalg.householder_qr))

    monkeypatch.setenv(linalg.GPU_QR_ENV, "xla")
    text = _lower_for_h100(fn(), A)
    assert "triton" not in text and "stablehlo.while" in text
    before = fn()(A)
    monkeypatch.delenv(linalg.GPU_QR_ENV)
    assert linalg.gpu_qr_method() == "pallas"
    text = _lower_for_h100(fn(), A)
    assert "__gpu$xla.gpu.triton" in text and "grid_x = 4 : i32" in text
    for a, b in zip(fn()(A), before, strict=True):
        np.testing.assert_array_equal(a, b)
    # the null space of the whole-body QP's solvers takes it: both of its QRs are kernels
    qp = [jnp.zeros((4, 74, 74)), jnp.zeros((4, 74)), A.transpose(0, 2, 1), jnp.zeros((4, 18))]
    ns = jax.jit(jax.vmap(lambda *a: ipqp.null_space(*a).Z))
    assert "__gpu$xla.gpu.triton" in _lower_for_h100(ns, *qp)
    monkeypatch.setenv(linalg.GPU_QR_ENV, "magma")
    with pytest.raises(ValueError, match="JAXDMPC_GPU_QR='magma' is invalid"):
        fn().lower(A)


def test_the_kernel_path_is_differentiable(monkeypatch):
    """With the kernel's dispatch (the default) householder_qr keeps a derivative: the XLA
    reflections' own, the same numbers as with ``JAXDMPC_GPU_QR=xla``."""
    rng = np.random.default_rng(1)
    A, D = (jnp.asarray(rng.standard_normal((20, 5)), jnp.float32) for _ in range(2))

    def jvp():
        return jax.jit(lambda a, d: jax.jvp(linalg.householder_qr, (a,), (d,)))(A, D)

    def grad():
        return jax.grad(lambda a: jnp.sum(linalg.householder_qr(a)[0][:, 5:] ** 3))(A)

    monkeypatch.delenv(linalg.GPU_QR_ENV, raising=False)
    kernel_path, g = jvp(), grad()
    monkeypatch.setenv(linalg.GPU_QR_ENV, "xla")
    for a, b in zip(jax.tree.leaves(kernel_path), jax.tree.leaves(jvp()), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(g, grad())
