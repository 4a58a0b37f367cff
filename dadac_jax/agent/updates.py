"""The parts of one update as pure functions of explicit inputs
(docs/design.md sections 4.3-4.7).

Critic half: the target networks at the prepared entries
(:func:`target_values`), the targets (:func:`critic_targets`), the critic
loss (:func:`critic_loss`) and one Adam step (:func:`adam_step`), together
:func:`critic_update`. Policy half: the actor loss (:func:`policy_loss`),
the temperature step and the Polyak updates, together :func:`policy_update`.

Shapes: ``B`` samples, ``E`` loss entries per sample (a window's offsets or
its draws, :mod:`dadac_jax.agent.estimators`), observation size ``O``,
actor-input size ``P``, action size ``A``.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import optax

from dadac_jax.agent import baselines, losses, targets
from dadac_jax.agent.estimators import PreparedBatch, TargetEstimator
from dadac_jax.agent.learner_state import LearnerState, Params, PolicyMetrics
from dadac_jax.agent.networks import CriticOutput, action_from_noise
from dadac_jax.agent.targets import zero_where_not
from dadac_jax.core.types import Batch

__all__ = [
    "UpdateConstants",
    "adam_step",
    "TargetValues",
    "target_values",
    "next_values",
    "CriticTargets",
    "critic_targets",
    "CriticStats",
    "critic_loss",
    "critic_update",
    "policy_loss",
    "policy_update",
    "finish_policy_step",
]


class UpdateConstants(NamedTuple):
    """What an update holds fixed (nothing traced): the flax modules, Adam's
    transform, the :class:`~dadac_jax.agent.estimators.TargetEstimator` and
    the config's switches and constants.

    Attributes:
      actor, critic: the flax modules.
      adam: ``optax.scale_by_adam`` (the direction; :func:`adam_step` scales it).
      estimator: how the targets' entries are chosen.
      distributional: a Gaussian twin critic with the DSAC-T loss.
      dsac_eps, clip_scale: DSAC-T's constants (:func:`dadac_jax.agent.losses.dsac_t_loss`).
      target_policy: the target's next actions come from the target actor.
      target_policy_tau: the target actor's Polyak rate; None: the traced ``tau``.
    """

    actor: Any
    critic: Any
    adam: Any
    estimator: TargetEstimator
    distributional: bool
    dsac_eps: float
    clip_scale: float
    target_policy: bool
    target_policy_tau: Optional[float]


def adam_step(params, grads, opt_state, lr, optimizer):
    """One Adam step with a traced learning rate: ``p - lr * adam(g)``.

    The traced rate lives in ``LearnerState.hparams``, so the optimizer
    state holds Adam's moments only (``optax.inject_hyperparams`` would add
    the rate and a count to it).
    """
    direction, opt_state = optimizer.update(grads, opt_state, params)
    params = jax.tree.map(lambda p, d: p - lr * d, params, direction)
    return params, opt_state


class TargetValues(NamedTuple):
    """The target networks at ``a'_k ~ pi(.|s'_k)``: ``mean [..., 2]`` and
    ``std [..., 2]`` (None for an expected-value critic) of the twin heads,
    heads last, and the entropy term ``alpha log pi(a'_k|s'_k) [...]``."""

    mean: jax.Array
    std: Optional[jax.Array]
    entropy_term: jax.Array


def target_values(actor, critic, actor_params, target_critic_params, log_alpha: jax.Array,
                  next_input: jax.Array, next_obs: jax.Array, noise: jax.Array) -> TargetValues:
    """``a'_k = tanh(mu + sigma noise_k)`` from ``actor_params`` (the online
    or the target actor) and the target twin critic at ``(s'_k, a'_k)``.

    The networks map over all leading axes (``[B, S]``, or ``[cycle, B, S]``),
    so every layer is one matmul over all samples and offsets: what ``vmap``
    over samples and offsets lowers to, without the head/offset transposes
    a nested ``vmap`` puts around the twin-head axis. No gradient flows.
    """
    alpha = jnp.exp(log_alpha)
    mean, log_std = actor.apply(actor_params, next_input)
    a_next, log_prob = action_from_noise(mean, log_std, noise)
    out = critic.apply(target_critic_params, next_obs, a_next)
    t_mean, t_std, ent = jax.lax.stop_gradient((out.mean, out.std, alpha * log_prob))
    t_mean = jnp.moveaxis(t_mean, 0, -1)  # heads last: small arrays
    t_std = None if t_std is None else jnp.moveaxis(t_std, 0, -1)
    return TargetValues(t_mean, t_std, ent)


def next_values(consts: UpdateConstants, state: LearnerState,
                prep: PreparedBatch) -> TargetValues:
    """:func:`target_values` at a prepared batch's inputs, with the state's
    target critic and its target actor (``target_policy``) or online actor."""
    next_actor = state.target_actor if consts.target_policy else state.params.actor
    return target_values(consts.actor, consts.critic, next_actor, state.target_critic,
                         state.params.log_alpha, prep.next_input, prep.next_obs, prep.noise)


class CriticTargets(NamedTuple):
    """Per-entry mean targets ``y [B, E]``, their PMF mix ``y_bar [B]`` and
    DSAC-T's sampled-return targets ``z [B, E]`` (None for an expected-value
    critic)."""

    y: jax.Array
    y_bar: jax.Array
    z: Optional[jax.Array]


def critic_targets(estimator: TargetEstimator, prep: PreparedBatch, terminated: jax.Array,
                   values: TargetValues, gamma: jax.Array, key: jax.Array,
                   distributional: bool) -> CriticTargets:
    """The targets of every entry.

    ``y_k = r_{t+k} + g_k (1 - term_{t+k}) (min_i mu'_i - alpha log pi)``,
    ``y_bar = sum_k w_k y_k``; with a distributional critic also
    ``z_k = r_{t+k} + g_k (1 - term_{t+k}) (mu'_* + sigma'_* clip(eps, -3, 3)
    - alpha log pi)`` from the head ``*`` with the smaller mean, ``eps ~ N(0, 1)``
    drawn from ``key`` (``g_k`` by the discount mode,
    :func:`dadac_jax.agent.targets.offset_targets`). ``terminated [B, W]``:
    the windows' flags.
    """
    t_mean = estimator.entry_values(values.mean)
    ent = estimator.entry_values(values.entropy_term)
    t_std = None if values.std is None else estimator.entry_values(values.std)
    one_step = estimator.entry_targets(prep, terminated, gamma)
    y = one_step(jnp.min(t_mean, axis=-1) - ent)
    y_bar = targets.mix_offsets(prep.weights, y)
    z = None
    if distributional:
        first_head = t_mean[..., 0] <= t_mean[..., 1]  # the head giving the min mean
        m_sel = jnp.where(first_head, t_mean[..., 0], t_mean[..., 1])
        s_sel = jnp.where(first_head, t_std[..., 0], t_std[..., 1])
        z = one_step(targets.sampled_value(m_sel, s_sel, jax.random.normal(key, m_sel.shape),
                                           ent))
    return CriticTargets(y, y_bar, z)


class CriticStats(NamedTuple):
    """What a critic loss computes beside the loss: the new running ``b``
    and ``omega`` ``[2]`` (unchanged for an expected-value critic), the
    batch-mean sigma and the mean Q over valid samples."""

    b: jax.Array
    omega: jax.Array
    mean_sigma: jax.Array
    mean_q: jax.Array


def critic_loss(critic, critic_params, obs: jax.Array, action: jax.Array, tgt: CriticTargets,
                weights: jax.Array, valid: jax.Array, b: jax.Array, omega: jax.Array,
                first: jax.Array, tau_b: jax.Array, distributional: bool, eps: float,
                clip_scale: float) -> tuple[jax.Array, CriticStats]:
    """The critic loss on ``Q(obs [B, O], action [B, A])``.

    Distributional (:func:`dadac_jax.agent.losses.dsac_t_loss`, per head and
    sample): ``b <- running mean of the batch-mean sigma``, ``omega <-
    running mean of the batch-mean sigma^2`` (rate ``tau_b``; set to the
    batch value when ``first``), then the DSAC-T surrogate over the entries
    with weights ``w``. Expected value: ``sum_i 1/2 (Q_i - y_bar)^2``. Either
    way a masked mean over ``valid`` samples, summed over the twin heads.
    """
    per_head_mean = jax.vmap(losses.masked_mean, in_axes=(0, None))  # [2, B] -> [2]
    out: CriticOutput = critic.apply(critic_params, obs, action)  # [2, B]
    if distributional:
        sigma = jax.lax.stop_gradient(out.std)
        batch_sigma = per_head_mean(sigma, valid)
        b = losses.running_average(b, batch_sigma, tau_b, first)
        omega = losses.running_average(omega, per_head_mean(sigma ** 2, valid), tau_b, first)
        over_samples = jax.vmap(losses.dsac_t_loss, in_axes=(0, 0, 0, 0, 0, None, None, None, None))
        over_heads = jax.vmap(over_samples, in_axes=(0, 0, None, None, None, 0, 0, None, None))
        loss_hb = over_heads(out.mean, out.std, tgt.y, tgt.z, weights, b, omega, eps, clip_scale)
        mean_sigma = jnp.mean(batch_sigma)
    else:
        loss_hb = losses.expected_value_loss(out.mean, tgt.y_bar[None])
        mean_sigma = jnp.zeros((), jnp.float32)
    loss = jnp.sum(per_head_mean(loss_hb, valid))
    mean_q = losses.masked_mean(jnp.mean(out.mean, axis=0), valid)
    return loss, CriticStats(b, omega, mean_sigma, mean_q)


def critic_update(consts: UpdateConstants, state: LearnerState, batch: Batch,
                  prep: PreparedBatch, values: TargetValues,
                  key: jax.Array) -> tuple[LearnerState, dict]:
    """The targets (:func:`critic_targets`, ``key`` for DSAC-T's sampled
    returns), the critic loss on the windows' first step and one Adam step;
    ``step`` advanced. ``batch``: the ``B`` windows of the critic's view."""
    hp = state.hparams
    tgt = critic_targets(consts.estimator, prep, batch.terminated, values, hp.gamma, key,
                         consts.distributional)
    valid = prep.valid
    obs0 = zero_where_not(valid, batch.obs[:, 0])
    act0 = zero_where_not(valid, batch.action[:, 0])
    loss_fn = lambda cp: critic_loss(  # noqa: E731
        consts.critic, cp, obs0, act0, tgt, prep.weights, valid, state.b, state.omega,
        state.step == 0, hp.tau_b, consts.distributional, consts.dsac_eps, consts.clip_scale)
    params = state.params
    (loss, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params.critic)
    critic_params, critic_opt = adam_step(params.critic, grads, state.critic_opt,
                                          hp.critic_lr, consts.adam)
    # ``step`` counts critic steps: advancing it here makes the running b
    # and omega (reset while step == 0) average over every caller's steps,
    # update's and critic_step's alike.
    state = state._replace(params=params._replace(critic=critic_params),
                           critic_opt=critic_opt, b=stats.b, omega=stats.omega,
                           step=state.step + 1)
    metrics = {
        "critic_loss": loss,
        "mean_sigma": stats.mean_sigma,
        "mean_q": stats.mean_q,
        "mean_target": losses.masked_mean(tgt.y_bar, valid),
        "mean_valid_offsets": jnp.mean(jnp.sum((prep.weights > 0).astype(jnp.float32), -1)),
        "valid_fraction": jnp.mean(valid.astype(jnp.float32)),
    }
    return state, metrics


def policy_loss(actor, critic, actor_params, critic_params, actor_input: jax.Array,
                obs: jax.Array, mask: jax.Array, alpha: jax.Array,
                key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The actor loss, ``mean_mask[alpha log pi(a|x) - min_i Q_i(s, a)]``
    with ``a ~ pi(.|x)`` reparameterised from ``key`` (``x = actor_input
    [B, P]``, ``s = obs [B, O]``; the critic held fixed). Returns the loss
    and ``log pi(a|x) [B]`` (no gradient) for the temperature loss."""
    critic_params = jax.lax.stop_gradient(critic_params)
    mean, log_std = actor.apply(actor_params, actor_input)
    a_new, log_prob = action_from_noise(mean, log_std, jax.random.normal(key, mean.shape))
    q = critic.apply(critic_params, obs, a_new).mean  # [2, B]
    loss = losses.masked_mean(losses.actor_loss(log_prob, jnp.min(q, axis=0), alpha), mask)
    return loss, jax.lax.stop_gradient(log_prob)


def policy_update(consts: UpdateConstants, state: LearnerState, view: baselines.CriticView,
                  key: jax.Array) -> LearnerState:
    """Actor (:func:`policy_loss`) and temperature steps on the window's
    first state, then the Polyak updates (:func:`finish_policy_step`)."""
    hp = state.hparams
    params = state.params
    alpha = jnp.exp(params.log_alpha)
    mask0 = view.critic.mask[:, 0]
    obs0 = zero_where_not(mask0, view.critic.obs[:, 0])
    actor_input = zero_where_not(mask0, view.actor_input)
    (a_loss, log_prob), a_grads = jax.value_and_grad(
        lambda ap: policy_loss(consts.actor, consts.critic, ap, params.critic, actor_input, obs0,
                               mask0, alpha, key), has_aux=True)(params.actor)
    return finish_policy_step(consts, state, a_loss, a_grads, log_prob, mask0)


def finish_policy_step(consts: UpdateConstants, state: LearnerState, a_loss: jax.Array,
                       a_grads, log_prob: jax.Array, mask: jax.Array) -> LearnerState:
    """The actor's Adam step on ``a_grads``, the temperature step on
    ``log_prob [B]`` (``log pi(a|x)`` at the samples' first states, ``mask``
    the valid ones) and the Polyak updates of the target critic (``tau``)
    and, with ``target_policy``, of the target actor.

    Temperature: ``L_alpha = mean[-log_alpha (log pi + target_entropy)]``
    (:func:`dadac_jax.agent.losses.temperature_loss`); Polyak:
    ``theta' <- (1 - tau) theta' + tau theta``.
    """
    hp = state.hparams
    params = state.params
    actor_params, actor_opt = adam_step(params.actor, a_grads, state.actor_opt,
                                        hp.actor_lr, consts.adam)
    al_loss, al_grad = jax.value_and_grad(lambda la: losses.masked_mean(
        losses.temperature_loss(la, log_prob, hp.target_entropy), mask))(params.log_alpha)
    log_alpha, alpha_opt = adam_step(params.log_alpha, al_grad, state.alpha_opt,
                                     hp.alpha_lr, consts.adam)
    target_critic = optax.incremental_update(params.critic, state.target_critic, hp.tau)
    target_actor = state.target_actor
    if consts.target_policy:
        tau_pi = hp.tau if consts.target_policy_tau is None else consts.target_policy_tau
        target_actor = optax.incremental_update(actor_params, target_actor, tau_pi)
    last = PolicyMetrics(a_loss, al_loss, -losses.masked_mean(log_prob, mask))
    return state._replace(params=Params(actor_params, params.critic, log_alpha),
                          target_critic=target_critic, actor_opt=actor_opt,
                          alpha_opt=alpha_opt, last_policy=last, target_actor=target_actor)
