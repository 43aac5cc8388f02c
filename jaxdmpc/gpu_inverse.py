r"""Batched inverses of small SPD matrices in one Pallas kernel (Triton on a GPU).

Why. Under ``vmap`` on a GPU, :func:`jaxdmpc.linalg.spd_inverse` was cuSOLVER's batched
Cholesky, a NaN select on its status, a triangular solve of a broadcast identity and the
product ``L^-T L^-1``: four kernels and a regularising pass, each reading and writing whole
n x n matrices of every instance (about 77 KB an instance for n = 40 in float32; the
compile-only H100 listing, ``experiments/aot_kernels.py``). The DMPC forms two such inverses
in every metric refresh and two in its first guess. Here one program of a kernel inverts one
matrix held in registers: it reads the matrix (and its Tikhonov scale) once and writes the
inverse once, 2 n^2 floats an instance.

What. The same inverse as the CPU's batched path (:func:`jaxdmpc.linalg.sweep_inverse`): the
matrix symmetrised, ``(M + M^T) / 2``, plus ``jitter * mean_diag * I`` (``mean_diag`` given, or
the symmetrised matrix's own mean diagonal), inverted by the sweep operator (Gauss-Jordan
elimination on the diagonal pivots, Goodnight 1979) over its n pivots; a pivot that is not
positive (a matrix not positive definite in float32) makes the whole inverse NaN, as
LAPACK's and cuSOLVER's Cholesky paths do. So a GPU and the CPU run one algorithm.

How. Triton needs power-of-two tiles: an n x n matrix sits in the top-left corner of a P x P
tile (:func:`tile_size`, P >= 16), the padding an identity that is never swept (masked loads
and stores read and write the n x n block only). A column of the tile is a masked sum (Triton
has no slicing). ``interpret=True`` runs the kernel on the CPU (the tests).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

MAX_N = 64  # the largest n inverted here (one 64 x 64 float32 tile a program); above: cuSOLVER


def default_warps(n: int) -> int:
    """Triton warps a program: one per 1024 tile entries (a 64-step tile: 4 warps, 63
    registers a thread, no spill; a 16-step tile: 1 warp; ptxas for sm_90a, BENCHMARKS.md)."""
    P = tile_size(n)
    return max(1, P * P // 1024)


def tile_size(n: int) -> int:
    """The power of two (at least 16) whose square tile holds an n x n matrix."""
    return max(16, 1 << (int(n) - 1).bit_length())


def _sweep_tile(M, n: int, P: int, jitter: float, md):
    """-(sweep of the regularised n x n block of the P x P tile M): its inverse, padding zero."""
    i = jax.lax.broadcasted_iota(jnp.int32, (P, P), 0)
    j = jax.lax.broadcasted_iota(jnp.int32, (P, P), 1)
    r = jax.lax.broadcasted_iota(jnp.int32, (P,), 0)
    inside = (i < n) & (j < n)
    eye = jnp.where(i == j, 1.0, 0.0).astype(M.dtype)
    M = 0.5 * (M + M.T)
    if md is None:
        md = jnp.sum(jnp.where(inside, M * eye, 0.0)) / n
    A = jnp.where(inside, M + (jitter * md) * eye, eye)

    def sweep(k, A):
        ek = r == k
        col = jnp.sum(jnp.where(ek[None, :], A, 0.0), axis=1)  # A[:, k]
        row = jnp.sum(jnp.where(ek[:, None], A, 0.0), axis=0)  # A[k, :]
        p = jnp.sum(jnp.where(ek, col, 0.0))
        p = jnp.where(p > 0, p, jnp.nan)  # not positive definite: NaN, as Cholesky's paths
        An = A - col[:, None] * row[None, :] / p
        An = jnp.where(ek[:, None], row[None, :] / p, An)
        An = jnp.where(ek[None, :], col[:, None] / p, An)
        return jnp.where(ek[:, None] & ek[None, :], -1.0 / p, An)

    return jnp.where(inside, -jax.lax.fori_loop(0, n, sweep, A), 0.0)


def batched_spd_inverse(
    M: jnp.ndarray,
    jitter: float,
    mean_diag: jnp.ndarray | None = None,
    *,
    interpret: bool = False,
    num_warps: int | None = None,
) -> jnp.ndarray:
    """Inverses of ``(M + M^T) / 2 + jitter * mean_diag * I``, M shape=(B, n, n), n <= MAX_N.

    ``mean_diag`` shape=(B,): each matrix's Tikhonov scale (default: its own mean diagonal).
    One Pallas program a matrix (``interpret``: Pallas' interpreter, for the CPU);
    ``num_warps``: Triton's warps a program (default :func:`default_warps`).
    """
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    B, n, n2 = M.shape
    if n != n2 or n > MAX_N:
        raise ValueError(f"M shape={M.shape}: square matrices of at most {MAX_N} rows allowed")
    P = tile_size(n)
    dtype = M.dtype
    given = mean_diag is not None
    # the scale rides in a (B, 16) block (Triton: power-of-two blocks), slot 0
    md = jnp.zeros((B, 16), dtype)
    if given:
        md = md.at[:, 0].set(jnp.asarray(mean_diag, dtype))

    def kernel(m_ref, md_ref, o_ref):
        i = jax.lax.broadcasted_iota(jnp.int32, (1, P, P), 1)
        j = jax.lax.broadcasted_iota(jnp.int32, (1, P, P), 2)
        inside = (i < n) & (j < n)
        A = plt.load(m_ref, mask=inside, other=0.0)[0]
        s = None
        if given:
            sc = md_ref[0]
            s = jnp.sum(jnp.where(jax.lax.broadcasted_iota(jnp.int32, (16,), 0) == 0, sc, 0.0))
        X = _sweep_tile(A, n, P, jitter, s)
        plt.store(o_ref, X[None], mask=inside)

    return pl.pallas_call(
        kernel,
        grid=(B,),
        in_specs=[
            pl.BlockSpec((1, P, P), lambda b: (b, 0, 0)),
            pl.BlockSpec((1, 16), lambda b: (b, 0)),
        ],
        out_specs=pl.BlockSpec((1, P, P), lambda b: (b, 0, 0)),
        out_shape=jax.ShapeDtypeStruct((B, n, n), dtype),
        interpret=interpret,
        compiler_params=plt.CompilerParams(num_warps=num_warps or default_warps(n)),
    )(M, md)


@functools.cache
def reference(jitter: float):
    """The same inverse in plain XLA operations, one matrix (the kernel's own tile code, for
    tests): ``reference(jitter)(M, mean_diag=None)``."""

    def one(M, md=None):
        n = M.shape[-1]
        P = tile_size(n)
        T = jnp.zeros((P, P), M.dtype).at[:n, :n].set(M)
        return _sweep_tile(T, n, P, jitter, md)[:n, :n]

    return one
