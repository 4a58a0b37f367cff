"""The learner's state and its interface: :class:`LearnerState` (a pytree of
arrays that every update reads and writes) and :class:`Learner` (the pure
functions :func:`dadac_jax.agent.learner.make_learner` returns)."""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Tuple

import jax
import numpy as np

from dadac_jax.agent.learner_config import Hyperparams, LearnerConfig
from dadac_jax.core import delays as delays_lib

__all__ = ["Params", "PolicyMetrics", "LearnerState", "Learner"]


class Params(NamedTuple):
    """Trainable parameters. ``act`` takes this (``state.params``)."""

    actor: Any
    critic: Any
    log_alpha: jax.Array


class PolicyMetrics(NamedTuple):
    """Metrics of the last actor/temperature step (reported on every call)."""

    actor_loss: jax.Array
    alpha_loss: jax.Array
    entropy: jax.Array


class LearnerState(NamedTuple):
    """Everything an update reads and writes (a pytree of arrays).

    Attributes:
      params: :class:`Params` (actor, twin critic, log_alpha).
      target_critic: Polyak-averaged twin-critic parameters.
      actor_opt, critic_opt, alpha_opt: Adam moment states.
      b: float32 ``[2]``, per head running average of the batch-mean sigma
        (DSAC-T clip scale; 0 for expected-value critics).
      omega: float32 ``[2]``, per head running average of the batch-mean
        sigma^2 (DSAC-T gradient scale; 0 for expected-value critics).
      step: int32, critic updates done so far.
      hparams: :class:`Hyperparams`.
      last_policy: :class:`PolicyMetrics` of the latest policy step.
      target_actor: Polyak-averaged actor parameters when
        ``config.target_policy``, else None (no leaves).
      pmf: float32 ``[W]``, the target's offset PMF when
        ``config.delay_model == "estimated"`` (traced data: replace it with
        ``state._replace(pmf=p)``, no recompilation), else None (the PMF is
        a constant of the program; no leaves).
    """

    params: Params
    target_critic: Any
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    b: jax.Array
    omega: jax.Array
    step: jax.Array
    hparams: Hyperparams
    last_policy: PolicyMetrics
    target_actor: Any = None
    pmf: Any = None


class Learner(NamedTuple):
    """Pure learner functions plus static facts about them.

    Attributes:
      init: ``init(key, hparams=None) -> LearnerState``.
      update: ``update(state, batch, key, do_policy=None) -> (state,
        metrics)``; one critic update (and every ``policy_delay``-th call,
        ``state.step % policy_delay == policy_delay - 1``, an actor,
        temperature and target update, after the critic step). ``batch`` is
        a :class:`~dadac_jax.core.types.Batch` with window >= ``window`` (extra
        positions are ignored); with ``segment_length = L > 1``, ``B / L``
        segments of at least ``L + window - 1`` positions. ``do_policy`` overrides
        the schedule with a bool; pass an *unbatched* one when vmapping over
        seeds (e.g. from a shared update counter, ``in_axes=(0, 0, 0,
        None)``): a predicate batched by vmap turns the ``lax.cond`` into a
        select that runs the policy half on every call.
      acting_params: ``acting_params(state) -> Params``, what ``act`` takes.
      update_cycle: ``update_cycle(state, batches, key) -> (state, metrics)``:
        ``policy_delay`` calls of ``update`` in one (``batches`` stacked
        ``[policy_delay, B, W, ...]``), with the target networks batched over
        the whole cycle; the same maths (docs/design.md section 4.7 compares
        the two).
      critic_step: ``critic_step(state, batch, key) -> (state, metrics)``,
        the critic half of ``update``, ``step`` advanced (so repeated calls
        carry DSAC-T's running b and omega as training does; for benchmarks
        and custom schedules).
      policy_step: ``policy_step(state, batch, key) -> state``, the actor,
        temperature and target half (``update`` runs it when
        ``step % policy_delay == policy_delay - 1``).
      act: ``act(params, obs, key, deterministic=False) -> action`` on
        unbatched ``[P]`` or batched ``[..., P]`` actor input (``P`` =
        ``policy_input_size``); ``deterministic`` may be a Python or traced
        bool.
      config: the :class:`LearnerConfig`.
      window: ``K + 1`` for value-correction variants, ``d + 1`` for bpql,
        ``K`` for dcac, 1 for sac/dsac/state_aug_mlp; the replay must sample
        windows at least this long.
      pmf: float32 numpy, the PMF used in the target (length ``window`` but
        for the baselines, whose one-step target has length 1); with an
        estimated delay the initial ``state.pmf`` (uniform).
      delay: the total-delay distribution given.
      obs_size, action_size, policy_input_size: ints.
      replay_fields: info fields the replay must store (default none).
      action_history: past actions the env must keep in ``info``
        (``envs.make(..., action_history=...)``; 0 unless a baseline).
      policy_input: ``policy_input(obs, info) -> actor input``.
      actor, critic: the flax modules.
      packet_ages: the env's packets must carry their ages
        (``envs.make(..., packet_ages=True)``; dcac).
    """

    init: Callable
    update: Callable
    act: Callable
    acting_params: Callable
    update_cycle: Callable
    critic_step: Callable
    policy_step: Callable
    config: LearnerConfig
    window: int
    pmf: np.ndarray
    delay: delays_lib.DelayDistribution
    obs_size: int
    action_size: int
    policy_input_size: int
    replay_fields: Tuple[str, ...]
    action_history: int
    policy_input: Callable
    actor: Any
    critic: Any
    packet_ages: bool = False
