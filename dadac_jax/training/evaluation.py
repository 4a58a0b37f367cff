"""Deterministic evaluation episodes on a delayed env, optionally recorded.

The trainer's periodic evaluation, :func:`dadac_jax.load_policy`'s users and
``experiments.evaluate`` all run episodes through :func:`run_episodes`, so
the same keys give the same episodes everywhere: the return
``experiments.evaluate`` reports for a checkpoint equals the evaluation the
trainer logged at that step (same episode count, same delays).

Keys: the trainer evaluates every seed at env step ``step`` with
:func:`evaluation_keys` ``(config.seed, step, seeds)``, i.e. seed ``i`` gets
``split(fold_in(PRNGKey(config.seed), step), seeds)[i]``; inside
:func:`run_episodes` that key is split into the envs' reset keys and one key
per step for the policy (unused by a deterministic policy).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

__all__ = ["Trajectory", "act_on_obs", "act_on_state", "episode_horizon", "evaluation_key", "evaluation_keys",
           "run_episodes"]


class Trajectory(NamedTuple):
    """What an evaluation saw, per step ``[T, episodes, ...]``.

    Step ``t`` holds the state the policy acted on (``obs``, the delayed
    observation; ``true_obs``, the simulator's current one; the ages of the
    observation held and of the action applied), the action sent and the
    reward and done flag that followed. ``frames`` are the simulator's body
    transforms before the step (``pipeline_state.x`` of the MJX tasks, for
    a 3-D viewer; None for the pure-JAX envs). Steps after an episode's end
    are padding: ``alive`` is False there.
    """

    obs: jax.Array
    true_obs: jax.Array
    obs_age: jax.Array
    action_age: jax.Array
    action: jax.Array
    reward: jax.Array
    done: jax.Array
    alive: jax.Array
    frames: Any


def episode_horizon(env) -> int:
    """Steps that bound one agent-side episode: the time limit, plus the
    largest total delay (the final packet may take that long to arrive),
    plus 2."""
    longest = getattr(env, "max_total_delay", None)  # over both phases of a delay switch
    return int(env.episode_length) + int(env.total_delay.max_delay if longest is None
                                         else longest) + 2


def evaluation_key(seed: int, step: int) -> jax.Array:
    """The key of the trainer's evaluation at env step ``step`` of a run
    whose first PRNG seed is ``seed`` (split over its seeds)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), step)


def evaluation_keys(seed: int, step: int, seeds: int) -> jax.Array:
    """:func:`evaluation_key` split over the run's seeds: ``[seeds, 2]``."""
    return jax.random.split(evaluation_key(seed, step), seeds)


def act_on_obs(learner, params, obs, info, key=None, deterministic: bool = True,
               missing_history: str = "") -> jax.Array:
    """The learner's action for a delayed observation ``obs`` (``[O]``, or
    batched over leading axes ``[..., O]``) with its env ``info``: the
    actor's input is ``learner.policy_input(obs, info)`` (the baselines add
    the last actions sent from ``info['action_history']``; a ValueError,
    ending with ``missing_history``, when it is not there). ``key`` None:
    ``PRNGKey(0)``."""
    info = {} if info is None else info
    if learner.action_history and "action_history" not in info:
        raise ValueError(f"this policy acts on the observation and the last "
                         f"{learner.action_history} actions sent, but the info given has no "
                         f"'action_history': {missing_history}")
    if learner.packet_ages and "obs_action_age" not in info:
        raise ValueError(f"this policy reads each packet's observation and action ages, but the "
                         f"info given has no 'obs_action_age': {missing_history}")
    policy_input = learner.policy_input
    for _ in range(obs.ndim - 1):
        policy_input = jax.vmap(policy_input)
    key = jax.random.PRNGKey(0) if key is None else key
    return learner.act(params, policy_input(obs, info), key, deterministic=deterministic)


def act_on_state(learner, params, state, key, deterministic: bool = True) -> jax.Array:
    """:func:`act_on_obs` for a delayed env state (one, or a batch)."""
    return act_on_obs(learner, params, state.obs, state.info, key, deterministic,
                      missing_history="make the env with envs.make(..., action_history="
                      f"{learner.action_history}"
                      f"{', packet_ages=True' if learner.packet_ages else ''}) "
                      "(Policy.make_env does)")


def run_episodes(env, act: Callable, params, key: jax.Array, episodes: int,
                 record: bool = False, horizon: Optional[int] = None, clock=None):
    """Runs ``episodes`` delayed envs side by side until each one's agent-side
    episode ends; pure (jit it).

    ``act(params, state, key) -> actions [episodes, A]`` for the batched
    state. The reset keys are ``split(k_reset, episodes)`` with
    ``k_reset, k_loop = split(key)``; step ``t`` acts with
    ``split(k_loop, horizon)[t]``. The return of an episode sums the agent's
    rewards up to and including its step with ``done``.

    ``clock``: the envs' own step count to start from (may be traced), for an
    env whose delays change with it (an observation-delay switch,
    ``DelayWrapper.with_clock``); None: a fresh env's.

    Returns ``returns [episodes]``, and with ``record`` also the
    :class:`Trajectory` (``[horizon, episodes, ...]``).
    """
    horizon = episode_horizon(env) if horizon is None else int(horizon)
    k_reset, k_loop = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(k_reset, episodes))
    if clock is not None:
        state = env.with_clock(state, clock)

    def step(carry, k):
        state, ret, alive = carry
        action = act(params, state, k)
        nxt = jax.vmap(env.step)(state, action)
        ret = ret + jnp.where(alive, nxt.reward, 0.0)
        seen = None
        if record:
            frames = getattr(state.pipeline_state, "x", None)
            seen = Trajectory(obs=state.obs, true_obs=state.info["true_obs"],
                              obs_age=state.info["obs_age"], action_age=state.info["action_age"],
                              action=action, reward=nxt.reward, done=nxt.done > 0, alive=alive,
                              frames=frames)
        alive = alive & (nxt.done <= 0)
        return (nxt, ret, alive), seen

    init = (state, jnp.zeros((episodes,), jnp.float32), jnp.ones((episodes,), bool))
    (_, returns, _), trajectory = jax.lax.scan(step, init, jax.random.split(k_loop, horizon))
    return (returns, trajectory) if record else returns
