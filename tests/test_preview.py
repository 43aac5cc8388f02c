"""Preview model (section III.B) against its own recurrence and between the two evaluations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdmpc.preview import (
    condensed_maps,
    integrator,
    jerks_from_accelerations,
    preview,
    preview_many,
)

# float32 dense products against cumulative sums over 40 steps, relative to the largest
# value: measured 5e-8 to 9e-8 (under one ulp, 1.2e-7); 1e-6 is about 8 ulps.
F32_TOL = 1e-6


def _recurrence(x0, u, dt):
    A, B = integrator(dt)
    x = np.array(x0, float)
    out = []
    for uk in u:
        x = A @ x + B[:, None] * uk[None]
        out.append(x.copy())
    return np.stack(out)  # (n, 3, axes)


@pytest.mark.parametrize("method", ["dense", "cumsum"])
def test_preview_matches_recurrence(method):
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(3, 2))
    u = rng.normal(size=(40, 2)) * 10
    ref = _recurrence(x0, u, 0.025)
    with jax.enable_x64(True):
        t = preview(jnp.asarray(x0), jnp.asarray(u), 0.025, method)
        got = np.stack([np.asarray(t.pos), np.asarray(t.vel), np.asarray(t.acc)], axis=1)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


def test_dense_equals_cumsum_float32():
    rng = np.random.default_rng(1)
    x0 = jnp.asarray(rng.normal(size=(3,)), jnp.float32)
    u = jnp.asarray(rng.normal(size=(40,)) * 10, jnp.float32)
    a, b = preview(x0, u, 0.025, "dense"), preview(x0, u, 0.025, "cumsum")
    for f in ("pos", "vel", "acc"):
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        assert np.max(np.abs(x - y)) <= F32_TOL * (1 + np.max(np.abs(x)))


def test_condensed_maps_are_the_closed_forms():
    """Entry (i, j) of the jerk -> state maps, k = i - j >= 0 steps apart, is the constant-
    jerk integrator's A^k B: position (1 + 3k + 3k^2) dt^3 / 6, velocity (2k + 1) dt^2 / 2,
    acceleration dt; zero above the diagonal (float64 maps: 1e-12 relative)."""
    dt, n = 0.01, 12
    m = condensed_maps(dt, n)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    k = (i - j).astype(float)
    lower = i >= j
    forms = {
        "u_pos": (1 + 3 * k + 3 * k**2) * dt**3 / 6,
        "u_vel": (2 * k + 1) * dt**2 / 2,
        "u_acc": np.full_like(k, dt),
    }
    for name, want in forms.items():
        np.testing.assert_allclose(
            np.asarray(getattr(m, name)), np.where(lower, want, 0.0), rtol=1e-12, atol=0
        )


def test_jerks_from_accelerations_inverts_preview():
    rng = np.random.default_rng(2)
    with jax.enable_x64(True):
        x0 = jnp.asarray(rng.normal(size=(3,)))
        u = jnp.asarray(rng.normal(size=(20,)))
        acc = preview(x0, u, 0.02).acc
        np.testing.assert_allclose(jerks_from_accelerations(x0[2], acc, 0.02), u, atol=1e-9)


def test_bad_method_is_rejected():
    with pytest.raises(ValueError, match="preview method"):
        preview(jnp.zeros(3), jnp.zeros(4), 0.1, "fft")


@pytest.mark.parametrize("method", ["dense", "cumsum"])
def test_preview_many_equals_separate_previews(method):
    """Stacked columns (CoM x, y; height; one more 1-D quantity) give each preview unchanged."""
    rng = np.random.default_rng(3)
    pairs = (
        (rng.normal(size=(3, 2)), rng.normal(size=(12, 2)) * 10),
        (rng.normal(size=(3,)), rng.normal(size=(12,)) * 10),
        (rng.normal(size=(3,)), rng.normal(size=(12,))),
    )
    with jax.enable_x64(True):
        got = preview_many(tuple((jnp.asarray(a), jnp.asarray(b)) for a, b in pairs), 0.025, method)
        for (x0, u), t in zip(pairs, got, strict=True):
            ref = preview(jnp.asarray(x0), jnp.asarray(u), 0.025, method)
            for q, r in zip(t, ref, strict=True):
                assert q.shape == r.shape
                np.testing.assert_allclose(q, r, rtol=1e-12, atol=1e-12)
