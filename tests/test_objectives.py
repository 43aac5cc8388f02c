"""Objectives (4)-(6), regularisers and costs (9): gradients against finite differences.

Finite differences run in float64 (x64 enabled per test): central differences with step
h = 1e-6 on costs of order 1e-2..1 give ~1e-9 truncation + rounding error, far below the
FD_RTOL tolerance, while float32 could not resolve them at all.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from known_problems import walking_problem

import jaxdmpc as jd
from jaxdmpc import objectives as obj
from jaxdmpc.preview import preview

FD_STEP = 1e-6
FD_RTOL = 1e-5  # relative to the gradient's norm
FD_ATOL = 1e-8  # times (1 + |f|): rounding of f over 2 h, ~1e-16 |f| / 1e-6


def _fd_check(f, x, rng, n_dirs=6):
    g = jax.grad(f)(x)
    gn = float(jnp.linalg.norm(g))
    for _ in range(n_dirs):
        d = jnp.asarray(rng.normal(size=x.shape))
        d = d / jnp.linalg.norm(d)
        fd = (f(x + FD_STEP * d) - f(x - FD_STEP * d)) / (2 * FD_STEP)
        tol = FD_RTOL * gn + FD_ATOL * (1 + abs(float(f(x))))
        assert abs(float(fd) - float(jnp.vdot(g, d))) <= tol, (fd, g @ d)


def _setup(push=(0.0, 0.3)):
    cfg = jd.DMPCConfig()
    p = walking_problem(cfg, push, dtype=jnp.float64)
    U, V = jd.dual_decomposition.first_guess(cfg, p)
    # Move away from the linear-MPC optimum, where the gradient of G^b would vanish.
    rng = np.random.default_rng(7)
    U = U * (1 + 0.1 * jnp.asarray(rng.normal(size=U.shape)))
    V = V + 0.2 * jnp.asarray(rng.normal(size=V.shape))
    U = U.at[: cfg.n_s].set(jd.dual_decomposition._feasible_phi(cfg, p, U[: cfg.n_s], V[: cfg.n_s]))
    return cfg, p, U, V


@pytest.mark.parametrize("push", [(0.0, 0.0), (0.0, 0.3), (0.4, -0.2)])
def test_cost_gradients_match_finite_differences(push):
    with jax.enable_x64(True):
        cfg, p, U, V = _setup(push)
        rng = np.random.default_rng(0)
        nb, ns, nt = cfg.n_b, cfg.n_s, cfg.n_t
        W = jnp.asarray(rng.normal(size=(nt, 2)))
        _fd_check(lambda u: obj.G_balance(cfg, p, u.reshape(nb, 2), V[:nb]), U[:nb].ravel(), rng)
        _fd_check(lambda v: obj.G_balance(cfg, p, U[:nb], v), V[:nb], rng)
        _fd_check(lambda u: obj.G_slippage(cfg, p, u.reshape(ns, 2), V[:ns]), U[:ns].ravel(), rng)
        _fd_check(lambda v: obj.G_slippage(cfg, p, U[:ns], v), V[:ns], rng)
        _fd_check(lambda w: obj.G_tipover(cfg, p, U[:nt], V[:nt], w.reshape(nt, 2)), W.ravel(), rng)
        _fd_check(lambda v: obj.G_tipover(cfg, p, U[:nt], v, W), V[:nt], rng)
        N = cfg.n_preview
        _fd_check(
            lambda x: obj.cost_11a(cfg, p, x[: 2 * N].reshape(N, 2), x[2 * N :]),
            jnp.concatenate([U.ravel(), V]),
            rng,
        )


def test_balance_reduces_to_cart_table_zmp_at_constant_height():
    """h^b (5) with z'' = 0 equals g^2 ||p^r - (c - z c''/g)||^2 (the Kajita ZMP objective)."""
    with jax.enable_x64(True):
        cfg, p, U, _ = _setup()
        V = jnp.zeros(cfg.n_b)
        c = preview(p.c0, U[: cfg.n_b], cfg.dt)
        z = preview(p.z0, V, cfg.dt)
        g = p.weights.gravity
        zmp = c.pos - z.pos[:, None] * c.acc / g
        expected = g**2 * jnp.sum((p.zmp_ref[: cfg.n_b] - zmp) ** 2, axis=-1)
        np.testing.assert_allclose(
            obj.h_balance(c, z, p.zmp_ref[: cfg.n_b], g), expected, rtol=1e-9, atol=1e-15
        )


def test_tipover_equals_balance_without_rotation_and_momentum_sign():
    with jax.enable_x64(True):
        cfg, p, U, V = _setup()
        n = cfg.n_t
        c = preview(p.c0, U[:n], cfg.dt)
        z = preview(p.z0, V[:n], cfg.dt)
        zero = jnp.zeros((n, 2))
        np.testing.assert_allclose(
            obj.h_tipover(c, z, zero, p.zmp_ref[:n], p.weights),
            obj.h_balance(c, z, p.zmp_ref[:n], p.weights.gravity),
        )
        # eq. (3): Hdot_y = I_y a''_y enters the x-row with +, Hdot_x the y-row with -.
        w = p.weights
        a = jnp.zeros((n, 2)).at[:, 1].set(1.0)
        r = obj.tipover_residual(c, z, a, p.zmp_ref[:n], w) - obj.zmp_residual(
            c, z, p.zmp_ref[:n], w.gravity
        )
        np.testing.assert_allclose(r[:, 0], w.inertia[1] / w.mass)
        np.testing.assert_allclose(r[:, 1], 0.0)


def test_slippage_barrier_domain():
    mu, g = 0.5, 9.81
    c_acc = jnp.array([[0.0, 0.0], [1.0, 0.0], [4.9, 0.0], [5.0, 0.0], [3.0, 4.0]])
    z_acc = jnp.zeros(5)
    h = obj.h_slippage(c_acc, z_acc, mu, g)
    assert float(h[0]) == 0.0
    assert np.isfinite(np.asarray(h[:3])).all()
    assert np.isinf(np.asarray(h[3:])).all()  # F_t >= mu F_n: outside the domain
    grads = jax.grad(
        lambda c: jnp.sum(
            jnp.where(
                jnp.isfinite(obj.h_slippage(c, z_acc, mu, g)), obj.h_slippage(c, z_acc, mu, g), 0.0
            )
        )
    )(c_acc)
    assert np.isfinite(np.asarray(grads)).all()  # never NaN, also outside
    # eq. (6) from the forces of eq. (1); the printed form loses ~1e-5 to cancellation in
    # float32 (which is why the library evaluates -log1p(-F_t^2 / (mu F_n)^2) instead).
    M = 33.0
    Fn, Ft = M * (g + z_acc[1]), M * jnp.linalg.norm(c_acc[1])
    np.testing.assert_allclose(
        h[1], -jnp.log(mu**2 * Fn**2 - Ft**2) + jnp.log(mu**2 * Fn**2), rtol=1e-4
    )


def test_cone_step_limit_is_the_boundary():
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        for _ in range(20):
            a = jnp.asarray(rng.normal(size=(5, 2)))
            s = jnp.asarray(rng.normal(size=5))
            b = jnp.asarray(rng.normal(size=(5, 2)) * 5)
            e = jnp.asarray(rng.normal(size=5) * 5)
            alpha = float(obj.cone_step_limit(a, b, s, e, 0.5, 9.81))
            assert alpha > 0
            assert bool(
                jnp.all(obj.in_cone(a + 0.999 * alpha * b, s + 0.999 * alpha * e, 0.5, 9.81))
            )
            if np.isfinite(alpha):
                assert not bool(
                    jnp.all(obj.in_cone(a + 1.001 * alpha * b, s + 1.001 * alpha * e, 0.5, 9.81))
                )


CONE_EXIT_RTOL = 1e-5
"""Relative error of cone_step_limit in float32 near the cone's surface: the measured error is
1.9e-7 (a few ulps of the sums of squares it solves from); 50x that."""


def test_cone_step_limit_keeps_its_digits_for_a_ray_that_moves_inward_first():
    """float32 starts within 1-40 ulps inside the cone's surface, each ray through the axis
    (b = -a): it leaves through the far side at alpha = 1 + mu s / ||a|| (about 2). The form
    -C / (B + sqrt(B^2 - AC)) cancels there (B < 0) and gave +inf, "never leaves", for 29 of
    these 4096 rays."""
    rng = np.random.default_rng(5)
    mu, g, n = 0.5, 9.81, 4096
    z = rng.uniform(-2, 2, n).astype(np.float32)
    th = rng.uniform(0, 2 * np.pi, n)
    r = mu * (g + z.astype(np.float64)) * (1 - rng.integers(1, 40, n) * 2.0**-24)
    a = np.stack([r * np.cos(th), r * np.sin(th)], -1).astype(np.float32)
    inside = np.asarray(obj.in_cone(jnp.asarray(a), jnp.asarray(z), mu, g))
    assert inside.sum() > 4000
    a, z = jnp.asarray(a[inside]), jnp.asarray(z[inside])
    zero = jnp.zeros((1,), jnp.float32)
    limit = jax.jit(
        jax.vmap(lambda a, z: obj.cone_step_limit(a[None], -a[None], z[None], zero, mu, g))
    )
    alpha = np.asarray(limit(a, z))
    exact = 1 + mu * (g + np.asarray(z, np.float64)) / np.linalg.norm(
        np.asarray(a, np.float64), axis=-1
    )
    assert np.all(np.isfinite(alpha))
    np.testing.assert_allclose(alpha, exact, rtol=CONE_EXIT_RTOL)
    # on the ray's far side: inside just before the limit, outside just after
    for f, want in ((0.999, True), (1.001, False)):
        got = obj.in_cone(a * (1 - f * alpha[:, None]), z, mu, g)
        assert bool(jnp.all(got == want)), f


# Along a ray, the closed forms of G^b's quartic and of G^s's log1p change against the
# difference of two direct evaluations, both in float64: rounding of the direct difference,
# ~1e-16 |G| / |dG| relative, and of the quartic's coefficients (sums of 40 products).
RAY_RTOL = 1e-9


def _ray_case(horizon: str, seed: int):
    """(cfg, p, U, V, dU, dV) in float64 (call under x64) over ``cfg.<horizon>`` steps: the
    moved first guess of :func:`_setup` and a random ray."""
    cfg, p, U, V = _setup()
    n = getattr(cfg, horizon)
    rng = np.random.default_rng(seed)
    dU = jnp.asarray(rng.normal(size=(n, 2))) * 0.3
    dV = jnp.asarray(rng.normal(size=(n,))) * 0.3
    return cfg, p, U[:n], V[:n], dU, dV


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_balance_ray_is_the_change_of_G_b(seed):
    with jax.enable_x64(True):
        cfg, p, U, V, dU, dV = _ray_case("n_b", seed)
        alphas = jnp.asarray([1.0, 0.5, 0.125, 1e-3, 0.0, 2.0])
        got = obj.G_balance_ray(cfg, p, U, V, dU, dV, alphas)
        G0 = obj.G_balance(cfg, p, U, V)
        for a, g in zip(alphas, got, strict=True):
            ref = obj.G_balance(cfg, p, U + a * dU, V + a * dV) - G0
            assert abs(float(g) - float(ref)) <= RAY_RTOL * (abs(float(ref)) + 1e-12 * abs(G0))
        assert float(got[4]) == 0.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_slippage_ray_is_the_change_of_G_s_and_inf_outside_the_cone(seed):
    with jax.enable_x64(True):
        cfg, p, U, V, dU, dV = _ray_case("n_s", seed)
        alphas = jnp.asarray([1e3, 1.0, 0.5, 0.125, 1e-3, 0.0])
        got = obj.G_slippage_ray(cfg, p, U, V, dU, dV, alphas)
        G0 = obj.G_slippage(cfg, p, U, V)
        assert np.isfinite(float(G0))
        for a, g in zip(alphas, got, strict=True):
            ref = obj.G_slippage(cfg, p, U + a * dU, V + a * dV) - G0
            if not np.isfinite(float(ref)):
                assert float(g) == np.inf, (float(a), float(g))
                continue
            assert abs(float(g) - float(ref)) <= RAY_RTOL * (abs(float(ref)) + 1e-12 * abs(G0))
        assert not np.isfinite(float(got[0]))  # a step of 1e3 leaves the friction cone


def test_ray_changes_are_resolved_below_float32_rounding_of_the_costs():
    """In float32, a step whose change of G^b or G^s is a few ulps of G: the closed forms
    give the float64 change to 1 %, where two float32 evaluations give it to no digit (the
    reason the sequential search exhausted its halvings near convergence, BENCHMARKS.md)."""
    with jax.enable_x64(True):
        cfg, p64, U, V = _setup()
        rng = np.random.default_rng(3)
        dU = jnp.asarray(rng.normal(size=U.shape)) * 0.3
        dV = jnp.asarray(rng.normal(size=V.shape)) * 0.3
        a = 1e-5
        ref_b = obj.G_balance(cfg, p64, U + a * dU, V + a * dV) - obj.G_balance(cfg, p64, U, V)
        ns = cfg.n_s
        ref_s = obj.G_slippage(cfg, p64, U[:ns] + a * dU[:ns], V[:ns] + a * dV[:ns])
        ref_s = ref_s - obj.G_slippage(cfg, p64, U[:ns], V[:ns])
        G_b, G_s = (
            float(obj.G_balance(cfg, p64, U, V)),
            float(obj.G_slippage(cfg, p64, U[:ns], V[:ns])),
        )
    f32 = lambda x: jax.tree.map(lambda y: jnp.asarray(y, jnp.float32), x)  # noqa: E731
    p, U, V, dU, dV = f32((p64, U, V, dU, dV))
    al = jnp.asarray([a], jnp.float32)
    got_b = float(obj.G_balance_ray(cfg, p, U, V, dU, dV, al)[0])
    got_s = float(obj.G_slippage_ray(cfg, p, U[:ns], V[:ns], dU[:ns], dV[:ns], al)[0])
    assert abs(float(ref_b)) < 1e3 * np.finfo(np.float32).eps * abs(G_b)  # a few ulps of G^b
    assert abs(float(ref_s)) < 1e3 * np.finfo(np.float32).eps * abs(G_s)
    assert abs(got_b - float(ref_b)) <= 1e-2 * abs(float(ref_b)), (got_b, float(ref_b))
    assert abs(got_s - float(ref_s)) <= 1e-2 * abs(float(ref_s)), (got_s, float(ref_s))


@pytest.mark.parametrize("scheme", ["admm", "dual"])
def test_consensus_ray_is_the_change_of_the_coupling_terms(scheme):
    with jax.enable_x64(True):
        cfg = jd.DMPCConfig(scheme=scheme)
        n = cfg.n_couple
        rng = np.random.default_rng(5)
        U, Phi = (jnp.asarray(rng.normal(size=(cfg.n_b, 2))) for _ in range(2))
        Th, V = (jnp.asarray(rng.normal(size=(cfg.n_b,))) for _ in range(2))
        phi, theta = jnp.asarray(rng.normal(size=(n, 2))), jnp.asarray(rng.normal(size=(n,)))
        dU, dT = jnp.asarray(rng.normal(size=U.shape)), jnp.asarray(rng.normal(size=Th.shape))
        rho = 3.0
        terms = jd.dual_decomposition._consensus_terms
        alphas = jnp.asarray([1.0, 0.25, 0.0, 3.0])
        e_u, e_v = Phi[:n] - U[:n], Th[:n] - V[:n]
        got = jd.dual_decomposition._consensus_ray(
            cfg, e_u, e_v, -dU[:n], dT[:n], phi, theta, rho, alphas
        )
        t0 = terms(cfg, U, Th, Phi, V, phi, theta, rho)
        for a, g in zip(alphas, got, strict=True):
            ref = terms(cfg, U + a * dU, Th + a * dT, Phi, V, phi, theta, rho) - t0
            assert abs(float(g) - float(ref)) <= RAY_RTOL * (1 + abs(float(ref)))
