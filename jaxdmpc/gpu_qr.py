r"""Batched complete QR of small tall matrices in one Pallas kernel (Triton on a GPU).

Why. :func:`jaxdmpc.linalg.householder_qr` (the whole-body QP's null space, 74 x 18, for
both its solvers) runs its m reflections as an XLA loop: under ``vmap`` on a GPU each of
its 18 trips is 9 kernels that read and write the n x m iterate and the reflectors (38.8 KB
a QP a trip in the compile-only H100 listing, ``experiments/aot_kernels.py --what wbc``:
about 700 KB a QP, more than an interior-point iteration). Here one program holds a matrix
in registers: it reads A once and writes R, the reflectors V and WY's T once (about 20 KB a
QP for 74 x 18); Q = I - (V T) Vᵀ is one XLA product after it. Measured on an H200 at batch
8192 (2026-12-25, BENCHMARKS.md): the interior point's QP 17.94 -> 16.63 ms, the ADMM's
8.38 -> 6.98 ms, the default closed loop 0.288 -> 0.315 of plain physics with the Gram term
in the inverse kernel beside it. The default on CUDA (:func:`jaxdmpc.linalg.gpu_qr_method`).

What. The same algorithm as :func:`jaxdmpc.linalg.householder_qr`, step for step: m
Householder reflections on the n x m matrix (``v = x - alpha e_k``, ``alpha = -sign(x_k)
|x|``, ``tau = 2 / vᵀv``, a zero column giving tau = 0), then the compact WY form ``Q = I -
V T Vᵀ`` with T by LAPACK's larft recurrence; R upper triangular, its diagonal not made
positive. Held in power-of-two tiles (n up to :data:`MAX_ROWS`, m up to :data:`MAX_COLS`),
the padding zero, masked loads and stores touching the n x m and n x n matrices only.
``interpret=True`` runs the kernel on the CPU (the tests).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MAX_ROWS = 128  # the largest n (one 128-row tile a program); above: the XLA reflections
MAX_COLS = 32  # the largest m
WARPS = 8  # Triton warps a program: 64 registers a thread, no spill (ptxas for sm_90a at 74 x 18,
# experiments/results/gpu_qr_ptxas.json: 1 warp 255 and a spill, 2 255, 4 255 and a spill)


def _pow2(k: int) -> int:
    return max(16, 1 << (int(k) - 1).bit_length())


def fits(n: int, m: int) -> bool:
    """Whether an n x m matrix (n >= m) is factored here."""
    return 1 <= m <= n and n <= MAX_ROWS and m <= MAX_COLS


def batched_householder_qr(
    A: jnp.ndarray, *, interpret: bool = False, num_warps: int = WARPS
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(Q, R)`` of each ``A[b]`` (A shape=(B, n, m), n >= m, :func:`fits`): Q (B, n, n)
    orthogonal and R (B, n, m) upper triangular with ``A[b] = Q[b] R[b]``, as
    :func:`jaxdmpc.linalg.householder_qr` computes them. One Pallas program a matrix
    (``interpret``: Pallas' interpreter, for the CPU; ``num_warps``: Triton's warps a
    program)."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    if A.ndim != 3 or not fits(A.shape[1], A.shape[2]):
        raise ValueError(
            f"A shape={A.shape}: (B, n, m) with 1 <= m <= n, n <= {MAX_ROWS} and m <= "
            f"{MAX_COLS} allowed"
        )
    B, n, m = A.shape
    PN, PM = _pow2(n), _pow2(m)
    dtype = A.dtype
    hi = jax.lax.Precision.HIGHEST

    def kernel(a_ref, r_ref, v_ref, t_ref):
        rows = jax.lax.broadcasted_iota(jnp.int32, (PN,), 0)
        cols = jax.lax.broadcasted_iota(jnp.int32, (PM,), 0)
        i, j = rows[:, None], cols[None, :]
        inside = (i < n) & (j < m)
        in_t = (cols[:, None] < m) & (j < m)
        R = plt.load(a_ref.at[pl.ds(0, 1), pl.ds(0, PN), pl.ds(0, PM)],
                     mask=inside[None], other=0.0)[0]  # fmt: skip

        def reflect(k, c):  # reflection k on R, its v into V's column k, tau_k
            R, V, tau = c
            at_k = cols == k
            x = jnp.where(rows >= k, jnp.sum(jnp.where(at_k[None, :], R, 0.0), axis=1), 0.0)
            xk = jnp.sum(jnp.where(rows == k, x, 0.0))
            norm = jnp.sqrt(jnp.sum(x * x))
            alpha = jnp.where(xk >= 0, -norm, norm)
            v = x - jnp.where(rows == k, alpha, 0.0)
            vv = jnp.sum(v * v)
            t = jnp.where(vv > 0, 2.0 / jnp.where(vv > 0, vv, 1.0), 0.0)
            vR = jnp.sum(v[:, None] * R, axis=0)  # vᵀ R
            R = R - (t * v)[:, None] * vR[None, :]
            return R, jnp.where(at_k[None, :], v[:, None], V), jnp.where(at_k, t, tau)

        zero = jnp.zeros((PN, PM), dtype)
        R, V, tau = jax.lax.fori_loop(0, m, reflect, (R, zero, jnp.zeros((PM,), dtype)))
        W = jnp.dot(V.T, V, precision=hi, preferred_element_type=dtype)  # v_j . v_i

        def larft(c, T):  # T[:, c] = -tau_c T (W[:c, c]) + tau_c e_c
            at_c = cols == c
            w = jnp.where(cols < c, jnp.sum(jnp.where(at_c[None, :], W, 0.0), axis=1), 0.0)
            tc = jnp.sum(jnp.where(at_c, tau, 0.0))
            col = -tc * jnp.sum(T * w[None, :], axis=1) + jnp.where(at_c, tc, 0.0)
            return jnp.where(at_c[None, :], col[:, None], T)

        T = jax.lax.fori_loop(0, m, larft, jnp.zeros((PM, PM), dtype))
        plt.store(v_ref.at[pl.ds(0, 1), pl.ds(0, PN), pl.ds(0, PM)], V[None], mask=inside[None])
        plt.store(t_ref.at[pl.ds(0, 1), pl.ds(0, PM), pl.ds(0, PM)], T[None], mask=in_t[None])
        plt.store(r_ref.at[pl.ds(0, 1), pl.ds(0, PN), pl.ds(0, PM)],
                  jnp.where(i <= j, R, 0.0)[None], mask=inside[None])  # fmt: skip

    R, V, T = pl.pallas_call(
        kernel,
        grid=(B,),
        in_specs=[pl.BlockSpec((1, PN, PM), lambda b: (b, 0, 0))],
        out_specs=[
            pl.BlockSpec((1, PN, PM), lambda b: (b, 0, 0)),
            pl.BlockSpec((1, PN, PM), lambda b: (b, 0, 0)),
            pl.BlockSpec((1, PM, PM), lambda b: (b, 0, 0)),
        ],
        out_shape=[
            jax.ShapeDtypeStruct((B, n, m), dtype),
            jax.ShapeDtypeStruct((B, n, m), dtype),
            jax.ShapeDtypeStruct((B, m, m), dtype),
        ],
        interpret=interpret,
        compiler_params=plt.CompilerParams(num_warps=num_warps),
    )(A)
    # Q = I - (V T) Vᵀ by XLA: one product pass, reading V and writing Q (the n x n tile in
    # the kernel held 212 registers a thread at 8 warps, one program an SM)
    VT = jnp.matmul(V, T, precision=hi)
    Q = jnp.eye(n, dtype=dtype)[None] - jnp.matmul(VT, jnp.swapaxes(V, 1, 2), precision=hi)
    return Q, R
