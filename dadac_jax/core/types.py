"""Pytree types shared by the replay and the learner.

Everything here is a ``NamedTuple`` (a pytree with no static fields), so it
passes through ``jax.jit``, ``jax.vmap``, ``lax.scan`` and ``shard_map``
unchanged.

Shapes below use ``B`` = batch, ``W`` = window (``K + 1`` consecutive
transitions of one environment), ``O`` = observation size, ``A`` = action
size.
"""

from __future__ import annotations

from typing import Any, Mapping, NamedTuple

import jax

__all__ = ["Transition", "Batch"]


class Transition(NamedTuple):
    """One agent-side transition (unbatched, or with leading env/time axes).

    Attributes:
      obs: float32 ``[O]``, the (delayed) observation the agent acted on.
      action: float32 ``[A]``, the action it sent, in ``[-1, 1]``.
      reward: float32 ``[]``, the reward the agent received for this step.
      next_obs: float32 ``[O]``, the observation after the step, taken
        *before* any auto-reset (the final observation at an episode end).
      terminated: bool ``[]``, the episode ended in a terminal state.
      truncated: bool ``[]``, the episode ended on a time limit.
      extras: ``{name: array}``, extra per-transition fields a learner asked
        the replay to keep (``Learner.replay_fields``; e.g. ``true_obs`` for
        an oracle critic). Empty by default: nothing is stored that no one
        asked for.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    extras: Mapping[str, Any] = {}


class Batch(NamedTuple):
    """A training batch of windows: ``B`` samples of ``W`` consecutive steps.

    Sample ``b`` is transitions ``t_b .. t_b + W - 1`` of a single environment
    row, in time order. ``mask[b, j]`` is False where position ``j`` runs past
    the written data or across the ring's overwrite point; the data there is
    arbitrary and must not be used (the learner's offset weights zero it).
    Episode boundaries are *not* masked here: they are in ``terminated`` /
    ``truncated``, and :func:`dadac_jax.agent.targets.offset_weights` cuts the
    window after the first one.

    Attributes:
      obs: float32 ``[B, W, O]``.
      action: float32 ``[B, W, A]``.
      reward: float32 ``[B, W]``.
      next_obs: float32 ``[B, W, O]``.
      terminated: bool ``[B, W]``.
      truncated: bool ``[B, W]``.
      mask: bool ``[B, W]``, True where the position is written buffer space.
      extras: ``{name: [B, W, ...]}``, as stored.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    mask: jax.Array
    extras: Mapping[str, Any] = {}

    @property
    def batch_size(self) -> int:
        return int(self.reward.shape[0])

    @property
    def window(self) -> int:
        return int(self.reward.shape[1])
