"""Delay-corrected critic targets (docs/design.md section 4).

All functions act on ONE unbatched window of ``K + 1`` consecutive
transitions ``t .. t+K`` of one environment (index ``k`` = offset); batch them
with ``jax.vmap`` (:func:`mix_offsets` and :func:`zero_where_not` take any
leading axes). ``K`` comes from the array shapes, so it is static.

Under a random total delay with PMF ``p`` (``p_k = P(delay = k)``), the reward
caused by the action at step ``t`` arrives ``k`` steps later with probability
``p_k``. The corrected target is the ``p``-weighted mixture, over offsets, of
one-step targets taken ``k`` steps later in the same trajectory:

    valid_k = no termination/truncation at t..t+k-1  and  t..t+k written
    w_k     = p_k valid_k / sum_j p_j valid_j
    g_k     = gamma                ("one", default: the authors' code and the
                                    later published version)
            = gamma ** max(k, 1)   ("offset", the seed paper's Eq. 5 as printed)
    y_k     = r_{t+k} + g_k (1 - terminated_{t+k}) V(next_obs_{t+k})
    target  = sum_k w_k y_k

with ``V`` the soft value ``Qbar(s', a') - alpha log pi(a' | s')``,
``a' ~ pi(. | s')``. With ``p`` one-hot at 0 this is the plain SAC target.
The same ``y_k`` formula with a sampled next return ``Z(s', a')`` in place of
``Qbar`` gives DSAC-T's sampled-return target ``z_k``
(:func:`offset_targets` of :func:`sampled_value`).

Offsets that are not valid may hold arbitrary data (even NaN, e.g. the next
episode or unwritten buffer space): every function here selects them away
with ``jnp.where`` rather than multiplying by zero, so nothing leaks.
"""

from __future__ import annotations

from typing import Optional, Tuple

import jax
import jax.numpy as jnp

__all__ = [
    "DISCOUNT_MODES",
    "DEFAULT_DISCOUNT_MODE",
    "check_discount_mode",
    "offset_valid",
    "offset_weights",
    "offset_discounts",
    "one_step_target",
    "offset_targets",
    "sampled_value",
    "mix_offsets",
    "zero_where_not",
    "clip_to_bound",
]

#: ``"offset"``: ``g_k = gamma ** max(k, 1)``; ``"one"``: ``g_k = gamma``.
DISCOUNT_MODES = ("offset", "one")

#: The default discount mode, ``"one"`` (docs/choices.md says why).
DEFAULT_DISCOUNT_MODE = "one"


def check_discount_mode(mode: str) -> str:
    """Returns ``mode`` or raises a ValueError naming it."""
    if mode not in DISCOUNT_MODES:
        raise ValueError(f"discount_mode must be one of {DISCOUNT_MODES}, got {mode!r}")
    return mode


def offset_valid(terminated: jax.Array, truncated: jax.Array,
                 in_buffer: Optional[jax.Array] = None) -> jax.Array:
    """Which offsets of a window may be used, bool ``[K+1]``.

    ``valid_k = not any(terminated_j or truncated_j for j < k)
    and all(in_buffer_j for j <= k)``.

    An end at ``t + k`` itself does not invalidate offset ``k``: its target
    cuts the bootstrap there (termination) or bootstraps from the pre-reset
    ``next_obs`` (truncation).

    Args:
      terminated: bool ``[K+1]``.
      truncated: bool ``[K+1]``.
      in_buffer: optional bool ``[K+1]``, transition ``t + k`` lies in written
        buffer space (default: all True).
    """
    terminated = jnp.asarray(terminated, bool)
    truncated = jnp.asarray(truncated, bool)
    if terminated.ndim != 1 or terminated.shape != truncated.shape:
        raise ValueError(f"terminated and truncated must both be [K+1], got shapes "
                         f"{terminated.shape} and {truncated.shape}")
    ended = (terminated | truncated).astype(jnp.int32)
    # Number of ends strictly before offset k (exclusive cumulative sum).
    ends_before = jnp.cumsum(ended) - ended
    valid = ends_before == 0
    if in_buffer is not None:
        in_buffer = jnp.asarray(in_buffer, bool)
        if in_buffer.shape != terminated.shape:
            raise ValueError(f"in_buffer must have shape {terminated.shape}, got {in_buffer.shape}")
        holes = jnp.cumsum((~in_buffer).astype(jnp.int32))
        valid = valid & (holes == 0)
    return valid


def offset_weights(pmf: jax.Array, terminated: jax.Array, truncated: jax.Array, *,
                   in_buffer: Optional[jax.Array] = None) -> Tuple[jax.Array, jax.Array]:
    """Mixture weights over offsets: ``w_k = p_k valid_k / sum_j p_j valid_j``.

    Args:
      pmf: float ``[K+1]``, total-delay PMF (index = delay).
      terminated, truncated: bool ``[K+1]``, the window's end flags.
      in_buffer: optional bool ``[K+1]`` (see :func:`offset_valid`).

    Returns:
      ``(weights, valid)``: float ``[K+1]`` weights summing to 1, and a bool
      scalar, False when no offset with ``p_k > 0`` is valid; the weights are
      then all 0 (never NaN) and the sample must be left out of the loss.
    """
    pmf = jnp.asarray(pmf)
    if pmf.ndim != 1 or pmf.shape != jnp.shape(terminated):
        raise ValueError(f"pmf must be [K+1] matching the flags {jnp.shape(terminated)}, "
                         f"got {pmf.shape}")
    valid_k = offset_valid(terminated, truncated, in_buffer)
    masked = jnp.where(valid_k, pmf, 0.0)
    total = jnp.sum(masked)
    ok = total > 0
    weights = jnp.where(ok, masked / jnp.where(ok, total, 1.0), 0.0)
    return weights, ok


def offset_discounts(max_delay: int, gamma, mode: str = DEFAULT_DISCOUNT_MODE) -> jax.Array:
    """Per-offset discounts ``g_k``, ``[max_delay + 1]``.

    ``"offset"``: ``g_k = gamma ** max(k, 1)`` = ``[gamma, gamma, gamma^2, ..,
    gamma^K]``; ``"one"``: ``g_k = gamma``. Built by products (exact for
    ``k <= 1``), so a traced ``gamma`` is fine.
    """
    check_discount_mode(mode)
    if int(max_delay) != max_delay or max_delay < 0:
        raise ValueError(f"max_delay must be a non-negative integer, got {max_delay!r}")
    gamma = jnp.asarray(gamma, jnp.float32)
    ones = jnp.full((int(max_delay) + 1,), 1.0, jnp.float32)
    if mode == "one":
        return gamma * ones
    powers = jnp.cumprod(gamma * ones)  # gamma^(k+1)
    return jnp.concatenate([powers[:1], powers[:-1]])  # gamma^max(k,1)


def offset_targets(reward: jax.Array, next_value: jax.Array, terminated: jax.Array,
                   gamma, discount_mode: str = DEFAULT_DISCOUNT_MODE) -> jax.Array:
    """One-step targets at every offset, float ``[K+1]`` (:func:`one_step_target`
    vmapped over ``k``).

    ``y_k = r_{t+k} + g_k (1 - terminated_{t+k}) next_value_k``.

    Args:
      reward: float ``[K+1]``, ``r_{t+k}``.
      next_value: float ``[K+1]``, soft value of ``next_obs_{t+k}`` (entropy
        term included).
      terminated: bool ``[K+1]``.
      gamma: discount (may be traced).
      discount_mode: ``"offset"`` or ``"one"``.
    """
    reward = jnp.asarray(reward, jnp.float32)
    g = offset_discounts(reward.shape[0] - 1, gamma, discount_mode)
    return jax.vmap(one_step_target)(reward, next_value, jnp.asarray(terminated, bool), g)


def one_step_target(reward, next_value, terminated, discount) -> jax.Array:
    """``r + discount (1 - terminated) next_value`` for one offset (scalars).

    A terminal next value is selected away, not multiplied by 0, so it may
    be anything (NaN included).
    """
    return reward + jnp.where(terminated, 0.0, discount * next_value)


def sampled_value(next_mean: jax.Array, next_std: jax.Array, noise: jax.Array,
                  entropy_term: jax.Array, noise_clip: float = 3.0) -> jax.Array:
    """DSAC-T's sampled soft next value (elementwise, any shape):
    ``next_mean + next_std clip(noise, -c, c) - entropy_term``."""
    eps = jnp.clip(noise, -noise_clip, noise_clip)
    return next_mean + next_std * eps - entropy_term


def mix_offsets(weights: jax.Array, y: jax.Array) -> jax.Array:
    """The PMF mix of per-offset targets, ``sum_k w_k y_k`` over the last axis.

    ``weights`` from :func:`offset_weights`; offsets with zero weight do not
    enter (selected away, so NaN there is harmless). With the one-step
    targets ``y_k`` of :func:`offset_targets` this is the corrected target.
    """
    return jnp.sum(jnp.where(weights > 0, weights * y, 0.0), axis=-1)


def zero_where_not(keep: jax.Array, x: jax.Array) -> jax.Array:
    """``x`` where ``keep`` (broadcast over trailing axes), else 0.

    What unused entries (an unwritten slot, the next episode) are set to
    before they reach a network: a masked-out NaN still poisons backprop
    through a net, a zero does not.
    """
    keep = keep.reshape(keep.shape + (1,) * (x.ndim - keep.ndim))
    return jnp.where(keep, x, jnp.zeros((), x.dtype))


def clip_to_bound(target: jax.Array, centre: jax.Array, bound: jax.Array) -> jax.Array:
    """``centre + clip(target - centre, -bound, bound)`` (DSAC-T's TD bound)."""
    return centre + jnp.clip(target - centre, -bound, bound)
