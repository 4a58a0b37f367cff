"""The env interface the delay transform wraps: :class:`State`, :class:`Env`,
:class:`Wrapper` and the time limit :class:`EpisodeWrapper`.

It is Brax's env interface (``brax.envs.base``): the same state fields in
the same order, the same methods and properties, the same ``info`` keys
from the time limit. Brax's MJX tasks satisfy it as they are, so the
transform wraps them and this project's pure-JAX envs alike, and importing
Brax (which imports MJX: about a second per process) is paid only by the
runs that step an MJX task.

``State`` fields:

* ``pipeline_state``: the simulator's physics state (any pytree),
* ``obs``: the observation, a flat float vector,
* ``reward``, ``done``: float32 scalars (``done`` 1.0 once the episode ended:
  termination, or the time limit),
* ``metrics``: the simulator's per-step metrics (a dict of scalars),
* ``info``: anything else the env or a wrapper carries (a dict).

:class:`EpisodeWrapper` ends an episode after ``episode_length`` env steps
(each ``action_repeat`` simulator steps) and keeps in ``info``:
``steps`` (env steps so far, float32), ``truncation`` (1.0 in the step the
time limit ended an episode that had not terminated), ``episode_done`` and
``episode_metrics`` (``sum_reward``, ``length`` and each metric, summed over
the episode so far).
"""

from __future__ import annotations

import abc
from typing import Any, Dict

import jax
import jax.numpy as jnp
from flax import struct

__all__ = ["State", "Env", "Wrapper", "EpisodeWrapper"]


@struct.dataclass
class State:
    """One (unbatched, or vmapped) env's state: see the module docstring."""

    pipeline_state: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: Dict[str, jax.Array] = struct.field(default_factory=dict)
    info: Dict[str, Any] = struct.field(default_factory=dict)


class Env(abc.ABC):
    """A pure env: ``reset(rng) -> State``, ``step(state, action) -> State``,
    both jittable; actions in ``[-1, 1]^action_size``."""

    @abc.abstractmethod
    def reset(self, rng: jax.Array) -> State:
        """The state of a new episode drawn with the key ``rng``."""

    @abc.abstractmethod
    def step(self, state: State, action: jax.Array) -> State:
        """The state after applying ``action`` in ``state``."""

    @property
    @abc.abstractmethod
    def observation_size(self) -> int:
        """Length of ``State.obs``."""

    @property
    @abc.abstractmethod
    def action_size(self) -> int:
        """Length of the action vector."""

    @property
    @abc.abstractmethod
    def backend(self) -> str:
        """The physics backend's name (``"jax"`` for a pure-JAX env)."""

    @property
    def unwrapped(self) -> "Env":
        """The innermost env (this one, unless it wraps another)."""
        return self


class Wrapper(Env):
    """An env that wraps ``env``; attributes it does not define are ``env``'s."""

    def __init__(self, env: Env):
        self.env = env

    def reset(self, rng: jax.Array) -> State:
        return self.env.reset(rng)

    def step(self, state: State, action: jax.Array) -> State:
        return self.env.step(state, action)

    @property
    def observation_size(self) -> int:
        return self.env.observation_size

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def backend(self) -> str:
        return self.env.backend

    @property
    def unwrapped(self) -> Env:
        return self.env.unwrapped

    def __getattr__(self, name):
        if name == "env":  # not set yet (e.g. while unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.env, name)


class EpisodeWrapper(Wrapper):
    """``env`` with a time limit of ``episode_length`` env steps, each
    ``action_repeat`` simulator steps whose rewards are summed; ``done`` is
    set when the limit is reached and ``info`` keeps the time limit's
    bookkeeping (module docstring)."""

    def __init__(self, env: Env, episode_length: int, action_repeat: int):
        super().__init__(env)
        self.episode_length = episode_length
        self.action_repeat = action_repeat

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        zero = jnp.zeros(rng.shape[:-1])
        totals = {"sum_reward": zero, "length": zero, **{k: zero for k in state.metrics}}
        info = {**state.info, "steps": zero, "truncation": zero, "episode_done": zero,
                "episode_metrics": totals}
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array) -> State:
        def one(s, _):
            s = self.env.step(s, action)
            return s, s.reward

        state, rewards = jax.lax.scan(one, state, (), self.action_repeat)
        reward = jnp.sum(rewards, axis=0)
        steps = state.info["steps"] + self.action_repeat
        at_limit = steps >= jnp.array(self.episode_length, dtype=jnp.int32)
        done = jnp.where(at_limit, jnp.ones_like(state.done), state.done)
        truncation = jnp.where(at_limit, 1 - state.done, jnp.zeros_like(state.done))
        keep = 1 - state.info["episode_done"]  # the totals restart after an episode's end
        totals = dict(state.info["episode_metrics"])
        totals["sum_reward"] = totals["sum_reward"] * keep + reward
        totals["length"] = totals["length"] * keep + self.action_repeat
        for k in state.metrics:
            if k != "reward":  # the reward's total is sum_reward
                totals[k] = totals[k] * keep + state.metrics[k]
        info = {**state.info, "steps": steps, "truncation": truncation, "episode_done": done,
                "episode_metrics": totals}
        return state.replace(reward=reward, done=done, info=info)
