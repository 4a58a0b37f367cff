"""Critic, actor and temperature losses (docs/design.md section 4).

Per-sample functions over unbatched arrays (offsets ``k = 0..K`` on the last
axis where present); batch them with ``jax.vmap`` and reduce with
:func:`masked_mean`. ``sg`` below is ``jax.lax.stop_gradient``.

DSAC-T distributional critic loss, one head with outputs ``(mu, sigma)``, one
sample, weights ``w_k`` over offsets:

    zc_k = sg(mu) + clip(z_k - sg(mu), -3 b, 3 b)
    L    = omega * sum_k w_k [ - sg((y_k - mu) / (sigma^2 + eps)) * mu
                               - sg(((zc_k - mu)^2 - sigma^2) / (sigma^3 + eps)) * sigma ]

so that

    dL/dmu    = -omega sum_k w_k (y_k - mu) / (sigma^2 + eps)
    dL/dsigma = -omega sum_k w_k ((zc_k - mu)^2 - sigma^2) / (sigma^3 + eps)

with ``y_k`` the mean target (min over the twin target means, soft),
``z_k`` the sampled-return target, ``b`` a running average of the batch-mean
``sigma`` (the clipping scale) and ``omega`` a running average of the batch-
mean ``sigma^2`` (variance-based gradient scaling). Targets, the clipping
centre, ``b`` and ``omega`` carry no gradient.

Expected-value twin critic (SAC): ``L = 1/2 (Q - sg(sum_k w_k y_k))^2`` per
head, whose gradient equals that of ``1/2 sum_k w_k (Q - y_k)^2``.

Actor: ``alpha log pi(a|s) - min_i Q_i(s, a)``, ``a ~ pi(.|s)``
reparameterised (distributional critics: ``Q_i`` = head mean).

Temperature: ``-log_alpha * sg(log pi(a|s) + target_entropy)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dadac_jax.agent.targets import clip_to_bound

__all__ = [
    "dsac_t_loss",
    "expected_value_loss",
    "actor_loss",
    "temperature_loss",
    "masked_mean",
    "running_average",
]

sg = jax.lax.stop_gradient


def dsac_t_loss(mu: jax.Array, sigma: jax.Array, y: jax.Array, z: jax.Array,
                weights: jax.Array, b: jax.Array, omega: jax.Array,
                eps: float = 0.1, clip_scale: float = 3.0) -> jax.Array:
    """DSAC-T surrogate for one head and one sample (see module docstring).

    Args:
      mu, sigma: scalars, the head's mean and std at ``(obs_t, action_t)``.
      y: ``[K+1]`` mean targets per offset.
      z: ``[K+1]`` sampled-return targets per offset (unclipped).
      weights: ``[K+1]`` offset weights (from ``targets.offset_weights``).
      b: running average of the batch-mean sigma (clip scale).
      omega: running average of the batch-mean sigma^2 (gradient scale).
      eps: the denominators' regulariser.
      clip_scale: ``z`` is clipped to ``mu +- clip_scale * b``.

    Returns:
      The scalar surrogate; its value is not a likelihood, its gradient is
      the DSAC-T update.
    """
    mu_c, sigma_c = sg(mu), sg(sigma)
    used = weights > 0  # unused offsets may hold anything: keep NaN out of the gradient too
    y = jnp.where(used, sg(y), mu_c)
    z = jnp.where(used, sg(z), mu_c)
    b, omega = sg(b), sg(omega)
    zc = clip_to_bound(z, mu_c, clip_scale * b)
    coef_mu = (y - mu_c) / (sigma_c ** 2 + eps)
    coef_sigma = ((zc - mu_c) ** 2 - sigma_c ** 2) / (sigma_c ** 3 + eps)
    per_offset = -(coef_mu * mu + coef_sigma * sigma)
    return omega * jnp.sum(jnp.where(weights > 0, weights * per_offset, 0.0))


def expected_value_loss(q: jax.Array, target: jax.Array) -> jax.Array:
    """``1/2 (q - sg(target))^2`` (one head, one sample)."""
    return 0.5 * (q - sg(target)) ** 2


def actor_loss(log_prob: jax.Array, q_min: jax.Array, alpha: jax.Array) -> jax.Array:
    """``sg(alpha) log pi(a|s) - q_min`` (one sample; ``q_min = min_i Q_i(s, a)``)."""
    return sg(alpha) * log_prob - q_min


def temperature_loss(log_alpha: jax.Array, log_prob: jax.Array, target_entropy) -> jax.Array:
    """``-log_alpha * sg(log pi + target_entropy)``: raises alpha when the
    entropy ``-log pi`` is below the target, lowers it when above."""
    return -log_alpha * sg(log_prob + target_entropy)


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``x`` over entries where ``mask`` is True; 0 if none are."""
    mask = jnp.asarray(mask, bool)
    n = jnp.sum(mask)
    return jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(n, 1)


def running_average(old: jax.Array, new: jax.Array, rate, first: jax.Array) -> jax.Array:
    """``new`` on the first update, else ``(1 - rate) old + rate new``."""
    return jnp.where(first, new, (1.0 - rate) * old + rate * new)
