"""Losses: DSAC-T gradients in closed form, expected-value, actor, temperature."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dadac_jax.agent import losses
from dadac_jax.agent.networks import action_from_noise
from tests.agent.reference import sample_action


def numpy_dsac_t_grads(mu, sigma, y, z, w, b, omega, eps):
    """docs/design.md section 4, with the clip done by hand."""
    d_mu = d_sigma = 0.0
    for k in range(len(y)):
        if w[k] == 0:
            continue
        zc = min(max(z[k], mu - 3 * b), mu + 3 * b)
        d_mu += -omega * w[k] * (y[k] - mu) / (sigma ** 2 + eps)
        d_sigma += -omega * w[k] * ((zc - mu) ** 2 - sigma ** 2) / (sigma ** 3 + eps)
    return d_mu, d_sigma


@pytest.mark.parametrize("seed", range(5))
def test_dsac_t_gradient_equals_closed_form(seed):
    rng = np.random.default_rng(seed)
    n = 6
    mu = np.float32(rng.normal())
    sigma = np.float32(rng.uniform(0.2, 3.0))
    y = (mu + 2 * rng.normal(size=n)).astype(np.float32)
    z = (mu + 8 * rng.normal(size=n)).astype(np.float32)  # some get clipped
    w = rng.random(n).astype(np.float32)
    w[rng.random(n) < 0.3] = 0.0
    w /= max(w.sum(), 1e-6)
    b, omega, eps = np.float32(rng.uniform(0.3, 1.5)), np.float32(rng.uniform(0.5, 2.0)), 0.1
    y_nan, z_nan = y.copy(), z.copy()
    y_nan[w == 0] = np.nan  # unused offsets: nothing leaks, not even into the gradient
    z_nan[w == 0] = np.nan

    grad = jax.grad(losses.dsac_t_loss, argnums=(0, 1, 2, 3, 4, 5, 6))(
        mu, sigma, y_nan, z_nan, w, b, omega, eps)
    g_mu, g_sigma, g_y, g_z, g_w, g_b, g_omega = (np.asarray(g) for g in grad)
    want_mu, want_sigma = numpy_dsac_t_grads(mu, sigma, y, z, w, b, omega, eps)
    np.testing.assert_allclose(g_mu, want_mu, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(g_sigma, want_sigma, rtol=1e-5, atol=1e-6)
    # Targets, clipping centre, b and omega carry no gradient.
    for g in (g_y, g_z, g_b, g_omega):
        np.testing.assert_array_equal(g, np.zeros_like(g))


def test_dsac_t_fixed_point_is_the_target_distribution():
    """Zero gradient when mu = mean target and sigma^2 = E[(z - mu)^2]."""
    y = jnp.array([1.0, 3.0])
    w = jnp.array([0.5, 0.5])
    z = jnp.array([0.0, 4.0])  # (z - 2)^2 = 4 each
    g = jax.grad(losses.dsac_t_loss, argnums=(0, 1))(2.0, 2.0, y, z, w, 10.0, 1.0)
    np.testing.assert_allclose(g, (0.0, 0.0), atol=1e-6)


def test_dsac_t_batched_with_vmap():
    rng = np.random.default_rng(0)
    bsz, n = 8, 4
    args = (rng.normal(size=bsz), rng.uniform(0.5, 1.0, bsz), rng.normal(size=(bsz, n)),
            rng.normal(size=(bsz, n)), np.full((bsz, n), 1.0 / n))
    f = jax.vmap(losses.dsac_t_loss, in_axes=(0, 0, 0, 0, 0, None, None))
    out = f(*(jnp.asarray(a, jnp.float32) for a in args), 1.0, 1.0)
    assert out.shape == (bsz,)
    one = losses.dsac_t_loss(*(jnp.asarray(a[3], jnp.float32) for a in args), 1.0, 1.0)
    np.testing.assert_allclose(out[3], one, rtol=1e-6)


def test_expected_value_loss_of_mixture_target():
    """grad of 1/2 (q - sum_k w_k y_k)^2 == grad of 1/2 sum_k w_k (q - y_k)^2."""
    y = jnp.array([1.0, -2.0, 5.0])
    w = jnp.array([0.2, 0.3, 0.5])
    g1 = jax.grad(lambda q: losses.expected_value_loss(q, jnp.sum(w * y)))(0.7)
    g2 = jax.grad(lambda q: jnp.sum(w * jax.vmap(losses.expected_value_loss, (None, 0))(q, y)))(0.7)
    np.testing.assert_allclose(g1, g2, rtol=1e-6)
    np.testing.assert_allclose(g1, 0.7 - float(jnp.sum(w * y)), rtol=1e-6)
    assert jax.grad(losses.expected_value_loss, argnums=1)(0.7, 1.0) == 0.0


def test_actor_and_temperature_losses():
    # actor: d/dlogp = alpha (no gradient into alpha), d/dq = -1
    g = jax.grad(losses.actor_loss, argnums=(0, 1, 2))(-1.0, 3.0, 0.2)
    np.testing.assert_allclose(g, (0.2, -1.0, 0.0), rtol=1e-6)
    # temperature: d/dlog_alpha = -(log_pi + target_entropy); entropy below target -> alpha up
    g = jax.grad(losses.temperature_loss, argnums=(0, 1))(0.0, 2.0, -1.0)
    np.testing.assert_allclose(g, (-1.0, 0.0), rtol=1e-6)


def test_masked_mean():
    x = jnp.array([1.0, np.nan, 3.0, 100.0])
    m = jnp.array([True, False, True, False])
    assert float(losses.masked_mean(x, m)) == 2.0
    assert float(losses.masked_mean(x, jnp.zeros(4, bool))) == 0.0
    g = jax.grad(lambda v: losses.masked_mean(v, m))(x)
    np.testing.assert_array_equal(g, [0.5, 0.0, 0.5, 0.0])


def test_running_average():
    assert float(losses.running_average(5.0, 1.0, 0.1, True)) == 1.0
    np.testing.assert_allclose(losses.running_average(5.0, 1.0, 0.1, False), 4.6, rtol=1e-6)


def test_tanh_gaussian_log_prob():
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(16, 3)).astype(np.float32)
    log_std = rng.uniform(-1, 0.5, (16, 3)).astype(np.float32)
    noise = rng.normal(size=(16, 3)).astype(np.float32)
    a, lp = action_from_noise(mean, log_std, noise)
    u = mean.astype(np.float64) + np.exp(log_std) * noise
    want = np.sum(-0.5 * noise.astype(np.float64) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
                  - np.log(1 - np.tanh(u) ** 2), axis=-1)
    np.testing.assert_allclose(a, np.tanh(u), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(lp, want, rtol=1e-4, atol=1e-4)
    # Saturated actions: finite log-prob (the naive formula gives inf).
    a, lp = action_from_noise(jnp.full((3,), 30.0), jnp.zeros(3), jnp.zeros(3))
    assert np.all(np.abs(a) == 1.0) and np.isfinite(lp)
    # distrax's tanh-transformed Gaussian: the same action and density
    key = jax.random.key(0)
    a_ref, lp_ref = sample_action(mean, log_std, key)
    a, lp = action_from_noise(mean, log_std, jax.random.normal(key, mean.shape))
    np.testing.assert_allclose(a, a_ref, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(lp, lp_ref, rtol=1e-5, atol=1e-5)
