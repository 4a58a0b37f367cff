"""What the delay-aware baselines see of a replay batch (docs/design.md section 5).

Both baselines act on an *augmented* observation, the delayed observation
followed by the last ``H`` actions sent, oldest first::

    x_t = [o_t, a_{t-H}, ..., a_{t-1}]          (zeros before the episode's first action)

and train an expected-value twin critic with a plain one-step target on a
*non-augmented* state. They differ in which state that is:

* **State Augmentation-MLP** (Wang et al., ICLR 2024), ``H = K`` (the largest
  total delay): an oracle critic on the simulator's true, undelayed state
  ``s_t`` (env info ``true_obs``) and the action sent, with the simulator's
  own reward and flags::

      Q(s_t, a_t) <- rho_t + gamma (1 - term_t) [min_i Q'_i(s_{t+1}, a') - alpha log pi(a'|x_{t+1})],
      a' ~ pi(.|x_{t+1})

  Transitions taken while the simulator is frozen (its episode ended, the
  final packet still in flight; ``env_stepped = 0``) are not real ones and
  are masked. Under an action delay the action sent at ``t`` is applied
  later: the oracle critic then scores the action sent, as the paper does.

* **BPQL** (Kim et al., NeurIPS 2023), ``H = d`` for an assumed constant
  delay ``d`` (default: the rounded mean of the total delay): a "beta" critic
  on the original observation space. Under a constant delay ``d`` the state
  the action ``a_t`` met, ``s_t``, is the observation delivered ``d`` steps
  later, so in a replay window ``t .. t+d`` the beta transition is::

      Q_beta(o_{t+d}, a_t) <- r_{t+d} + gamma (1 - term_{t+d})
                              [min_i Q'_i(o'_{t+d}, a') - alpha log pi(a'|x_{t+1})],
      a' ~ pi(.|x_{t+1})

  valid only when the window is written and no episode ends before ``t+d``.
  The actor maximises ``Q_beta(o_{t+d}, pi(x_t))``. Under a random delay the
  alignment is only right on average: that mismatch is BPQL's assumption.

Both views are built from fields the delayed env writes into ``info`` and
the replay stores (``Learner.replay_fields``); the next augmented
observation is derived, not stored: ``next history = history[1:] + [a_t]``.
"""

from __future__ import annotations

import math
from typing import Mapping, NamedTuple

import jax
import jax.numpy as jnp

from dadac_jax.core.types import Batch

__all__ = [
    "CriticView",
    "state_aug_history",
    "state_aug_fields",
    "bpql_history",
    "bpql_fields",
    "bpql_window",
    "augment",
    "next_history",
    "state_aug_view",
    "bpql_view",
]

_STATE_AUG_FIELDS = ("true_obs", "next_true_obs", "env_reward", "env_terminated",
                     "env_truncated", "env_stepped")


class CriticView(NamedTuple):
    """What the critic and actor of one update see, per sample.

    ``critic`` is a window-``W'`` :class:`Batch` whose ``obs`` / ``next_obs``
    are the critic's state inputs; ``actor_input [B, P]`` is the actor's input
    at the sample's first step; ``next_actor_input [B, W', P]`` the actor's
    input for each target's next action.
    """

    critic: Batch
    actor_input: jax.Array
    next_actor_input: jax.Array


def state_aug_history(max_delay: int, mean_delay: float, bpql_delay=None) -> int:
    """State Augmentation-MLP's ``H``: the largest total delay ``K``."""
    return int(max_delay)


def bpql_history(max_delay: int, mean_delay: float, bpql_delay=None) -> int:
    """BPQL's ``H = d``: ``bpql_delay``, or the total delay's mean rounded half up."""
    return int(math.floor(float(mean_delay) + 0.5)) if bpql_delay is None else int(bpql_delay)


def _history_field(history: int) -> tuple:
    return ("action_history",) if history > 0 else ()


def state_aug_fields(history: int) -> tuple:
    """What the replay keeps for State Augmentation-MLP: the history, and the
    simulator's own state, reward and flags for the oracle critic."""
    return _history_field(history) + _STATE_AUG_FIELDS


def bpql_fields(history: int) -> tuple:
    """What the replay keeps for BPQL: the action history."""
    return _history_field(history)


def bpql_window(target_window: int, history: int) -> int:
    """BPQL samples ``d + 1`` consecutive transitions (its beta transition
    is at window position ``d``)."""
    return history + 1


def augment(obs: jax.Array, info: Mapping[str, jax.Array]) -> jax.Array:
    """``[o, a_{t-H}, ..., a_{t-1}]``: ``obs [..., O]``, ``info["action_history"] [..., H, A]``.

    With no ``action_history`` in ``info`` (``H = 0``) this is ``obs``.
    """
    if "action_history" not in info:
        return obs
    hist = info["action_history"]
    return jnp.concatenate([obs, hist.reshape(hist.shape[:-2] + (-1,))], axis=-1)


def next_history(history: jax.Array, action: jax.Array) -> jax.Array:
    """The history after sending ``action``: ``history [..., H, A]`` shifted, ``action`` last."""
    return jnp.concatenate([history[..., 1:, :], action[..., None, :]], axis=-2)


def _next_augmented(batch: Batch, j: int, policy_input=augment) -> jax.Array:
    """``x_{t+j+1}`` of every sample, ``[B, P]``, from window position ``j``."""
    if "action_history" not in batch.extras:
        return policy_input(batch.next_obs[:, j], {})
    hist = next_history(batch.extras["action_history"][:, j], batch.action[:, j])
    return policy_input(batch.next_obs[:, j], {"action_history": hist})


def _augmented(batch: Batch, j: int, policy_input=augment) -> jax.Array:
    return policy_input(batch.obs[:, j], {k: v[:, j] for k, v in batch.extras.items()
                                          if k == "action_history"})


def _one_step(obs, action, reward, next_obs, terminated, truncated, mask) -> Batch:
    """A window-1 :class:`Batch` from per-sample ``[B, ...]`` arrays."""
    w1 = lambda x: x[:, None]  # noqa: E731
    return Batch(obs=w1(obs), action=w1(action), reward=w1(reward), next_obs=w1(next_obs),
                 terminated=w1(terminated), truncated=w1(truncated), mask=w1(mask), extras={})


def state_aug_view(batch: Batch, history: int = 0, policy_input=augment) -> CriticView:
    """State Augmentation-MLP: the oracle critic's one-step transition (window 1).

    ``policy_input(obs, {"action_history": h})`` builds the actor's input
    (default :func:`augment`); ``history`` is read from the batch's
    ``action_history`` itself (the argument keeps the views' one signature)."""
    e = batch.extras
    critic = _one_step(e["true_obs"][:, 0], batch.action[:, 0], e["env_reward"][:, 0],
                       e["next_true_obs"][:, 0], e["env_terminated"][:, 0] > 0,
                       e["env_truncated"][:, 0] > 0,
                       batch.mask[:, 0] & (e["env_stepped"][:, 0] > 0))
    return CriticView(critic, _augmented(batch, 0, policy_input),
                      _next_augmented(batch, 0, policy_input)[:, None])


def bpql_view(batch: Batch, delay: int, policy_input=augment) -> CriticView:
    """BPQL: the beta critic's transition at window position ``delay`` (window ``delay + 1``)."""
    d = int(delay)
    ended_before = (batch.terminated[:, :d] | batch.truncated[:, :d]).any(axis=1)
    valid = batch.mask[:, :d + 1].all(axis=1) & ~ended_before
    critic = _one_step(batch.obs[:, d], batch.action[:, 0], batch.reward[:, d],
                       batch.next_obs[:, d], batch.terminated[:, d], batch.truncated[:, d], valid)
    return CriticView(critic, _augmented(batch, 0, policy_input),
                      _next_augmented(batch, 0, policy_input)[:, None])
