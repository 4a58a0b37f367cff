"""JAX references the agent tests compare the library against (beside the
plain numpy references of ``test_learner_by_hand.py``, ``test_targets.py``
and ``test_losses.py``).

* :func:`corrected_target` and :func:`sampled_offset_targets`: one window's
  corrected and sampled-return targets written as the equations of
  docs/design.md section 4.3 / 4.5 compose them from the per-offset pieces
  of :mod:`dadac_jax.agent.targets` (the learner reaches the same numbers
  batched, through :func:`dadac_jax.agent.updates.critic_targets`);
* :func:`sample_action`: distrax's tanh-transformed Gaussian, an
  independent implementation of the density of
  :func:`dadac_jax.agent.networks.action_from_noise`.
"""

from __future__ import annotations

import distrax
import jax.numpy as jnp

from dadac_jax.agent import targets


def corrected_target(reward, next_value, terminated, weights, gamma,
                     discount_mode: str = targets.DEFAULT_DISCOUNT_MODE):
    """``sum_k w_k y_k``, ``y_k = r_{t+k} + g_k (1 - terminated_{t+k}) next_value_k``
    for one window (a scalar)."""
    y = targets.offset_targets(reward, next_value, terminated, gamma, discount_mode)
    return targets.mix_offsets(weights, y)


def sampled_offset_targets(reward, next_mean, next_std, noise, entropy_term, terminated, gamma,
                           discount_mode: str = targets.DEFAULT_DISCOUNT_MODE,
                           noise_clip: float = 3.0):
    """DSAC-T's sampled-return targets of one window, ``[K+1]``:
    ``z_k = r_{t+k} + g_k (1 - terminated_{t+k}) (next_mean_k + next_std_k
    clip(noise_k, -c, c) - entropy_term_k)``."""
    value = targets.sampled_value(next_mean, next_std, noise, entropy_term, noise_clip)
    return targets.offset_targets(reward, value, terminated, gamma, discount_mode)


def sample_action(mean, log_std, key):
    """``a = tanh(u)``, ``u ~ N(mean, exp(log_std))`` drawn from ``key``, and
    ``log pi(a)``, by distrax (``Transformed(MultivariateNormalDiag, Tanh)``);
    distrax draws ``u = mean + std * jax.random.normal(key, mean.shape)``."""
    base = distrax.MultivariateNormalDiag(loc=mean, scale_diag=jnp.exp(log_std))
    dist = distrax.Transformed(base, distrax.Block(distrax.Tanh(), ndims=1))
    return dist.sample_and_log_prob(seed=key)
