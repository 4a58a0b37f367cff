"""DCAC, the Delay-Correcting Actor-Critic (Bouteiller, Ramstedt et al.,
"Reinforcement Learning with Random Delays", ICLR 2021), as pure functions
(docs/design.md section 5, "DCAC").

**Augmented state.** The agent acts on what it knows of the delays::

    x_t = [o_t, u_t, onehot(omega_t), onehot(beta_t)]

``o_t`` the delayed observation, ``u_t`` the last ``K`` actions sent (oldest
first; ``K`` the largest total delay), ``omega_t`` the held packet's age
(env info ``obs_age``) and ``beta_t`` the age, when the packet was made, of
the action that produced it (``obs_action_age``), each one-hot of width
``K + 1``. ``omega_t + beta_t`` is that action's age now: the observation
in ``x_t`` was produced by the action sent ``omega_t + beta_t`` steps ago.

**Which actions had not arrived.** In a replay window of ``K`` transitions,
``x_0 .. x_K`` (``x_{i+1}`` the state after position ``i``), the
observation of ``x_{i+1}`` was produced by ``a_{i - omega_{i+1} - beta_{i+1}}``,
so it depends on the window's own actions ``a_0, a_1, ...`` iff
``omega_{i+1} + beta_{i+1} <= i``. With every total delay at least 1,
``x_1`` never does. The first state that does is ``x_{m*+1}``,

    m* = min({K} U {i in 1..K-1 : omega_{i+1} + beta_{i+1} <= i}),

so ``x_1 .. x_{m*}`` and the rewards ``r_0 .. r_{m*-1}`` do not depend on
``a_0 .. a_{m*-1}`` at all: those actions can be re-drawn from the current
policy and the sub-trajectory stays a sample of it ("partial trajectory
resampling"). ``n = m* - 1``; within a window the horizon is cut at the
first episode end and at the last written position (``h = min(n, e)``,
:func:`horizon`).

**Resampled chain.** ``x'_0 = x_0``; for ``i >= 0``,
``a'_i ~ pi(.|x'_i)`` and ``x'_{i+1}`` is ``x_{i+1}`` with the newest
``i + 1`` actions of its buffer, ``a_0 .. a_i``, replaced by
``a'_0 .. a'_i`` (:func:`chain`).

**Target and losses** (twin state-value critics ``V_1, V_2`` on ``x``,
target critics ``V'``, temperature ``alpha``)::

    y = sum_{j<=h} gamma^j (r_j - alpha log pi(a'_j|x'_j))
        + gamma^(h+1) (1 - term_h) min_i V'_i(x'_{h+1})
    L_V  = sum_i 1/2 (V_i(x_0) - y)^2
    L_pi = -[sum_{j<=h} gamma^j (-alpha log pi(a'_j|x'_j))
             + gamma^(h+1) (1 - term_h) min_i V_i(x'_{h+1})]

``L_pi``'s gradient flows through every re-drawn action of the chain
(reparameterised), and so through the buffers of the later states; the
critic's parameters are held fixed in it. Rewards carry no gradient: they
do not depend on the re-drawn actions.
"""

from __future__ import annotations

import functools
from typing import Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp

from dadac_jax.agent.networks import action_from_noise
from dadac_jax.agent.targets import zero_where_not
from dadac_jax.core.types import Batch

__all__ = [
    "FIELDS",
    "check_total_delay",
    "history",
    "fields",
    "window",
    "augment",
    "policy_input",
    "input_size",
    "ChainInputs",
    "chain_inputs",
    "horizon",
    "Chain",
    "chain",
    "discounts",
    "target",
    "actor_objective",
]

#: The env info fields DCAC reads (the env must be made with ``packet_ages``).
FIELDS = ("action_history", "obs_age", "obs_action_age", "next_obs_age", "next_obs_action_age")


def check_total_delay(delay, who: str) -> None:
    """A ValueError, led by ``who``, when the total ``delay`` (a
    ``DelayDistribution``) can be 0: DCAC's first transition of a window must
    never depend on the window's own action."""
    if delay.pmf[0] > 0:
        raise ValueError(f"{who} needs every total delay (obs + action) to be at least 1 step; "
                         f"the total delay {delay.name!r} is 0 with probability "
                         f"{float(delay.pmf[0]):.3g}")


def history(max_delay: int, mean_delay: float, bpql_delay=None) -> int:
    """DCAC's action buffer ``K``: the largest total delay."""
    return int(max_delay)


def fields(history: int) -> tuple:
    """What the replay keeps for DCAC: the buffer and the packets' ages."""
    return FIELDS


def window(target_window: int, history: int) -> int:
    """DCAC samples ``K`` consecutive transitions: the states ``x_0 .. x_K``."""
    return history


def augment(obs: jax.Array, info: Mapping[str, jax.Array], width: int) -> jax.Array:
    """``x = [o, u, onehot(omega), onehot(beta)]``: ``obs [..., O]``,
    ``info["action_history"] [..., K, A]``, ``info["obs_age"]`` and
    ``info["obs_action_age"]`` ``[...]``, one-hots of ``width``."""
    hist = info["action_history"]
    return jnp.concatenate([
        obs, hist.reshape(hist.shape[:-2] + (-1,)),
        jax.nn.one_hot(info["obs_age"], width, dtype=obs.dtype),
        jax.nn.one_hot(info["obs_action_age"], width, dtype=obs.dtype)], axis=-1)


def policy_input(history: int) -> Callable:
    """The actor's (and critics') input hook ``(obs, info) -> x`` for a
    buffer of ``K = history`` actions."""
    return functools.partial(augment, width=history + 1)


def input_size(obs_size: int, action_size: int, history: int) -> int:
    """``O + K A + 2 (K + 1)``."""
    return obs_size + history * action_size + 2 * (history + 1)


class ChainInputs(NamedTuple):
    """What one window gives the chain (one sample, ``W = K`` positions).

    ``obs0 [O]``, ``hist0 [K, A]``, ``age0``, ``action_age0``: ``x_0``;
    ``next_obs [W, O]``, ``next_hist [W, K, A]``, ``next_age [W]``,
    ``next_action_age [W]``: ``x_{i+1}`` as left by position ``i`` (before
    any reset), its buffer ending with ``a_0 .. a_i``.
    """

    obs0: jax.Array
    hist0: jax.Array
    age0: jax.Array
    action_age0: jax.Array
    next_obs: jax.Array
    next_hist: jax.Array
    next_age: jax.Array
    next_action_age: jax.Array


def chain_inputs(batch: Batch) -> ChainInputs:
    """The :class:`ChainInputs` of a batch's windows (leading ``[B]``); the
    buffer after position ``i`` is ``hist_i`` shifted, ``a_i`` last."""
    e = batch.extras
    hist = e["action_history"]
    next_hist = jnp.concatenate([hist[:, :, 1:], batch.action[:, :, None]], axis=2)
    return ChainInputs(batch.obs[:, 0], hist[:, 0], e["obs_age"][:, 0],
                       e["obs_action_age"][:, 0], batch.next_obs, next_hist,
                       e["next_obs_age"], e["next_obs_action_age"])


def horizon(next_total: jax.Array, ended: jax.Array, written: jax.Array) -> jax.Array:
    """The last reward index ``h`` of one window's target (int32).

    ``next_total [W]``: ``omega + beta`` of ``x_{i+1}``; ``ended [W]``: an
    episode ends at position ``i``; ``written [W]``: position ``i`` is in
    the buffer. ``n = m* - 1`` with ``m* = min({W} U {i in 1..W-1 :
    next_total_i <= i})``; ``e`` = the last position such that every
    position up to it is written and no episode ends before it;
    ``h = min(n, e)`` (``-1`` when position 0 is not written).
    """
    w = next_total.shape[0]
    i = jnp.arange(w, dtype=jnp.int32)
    reaches = (next_total <= i) & (i >= 1)
    m_star = jnp.min(jnp.where(reaches, i, w))
    usable = jnp.cumprod(written & jnp.concatenate([jnp.ones((1,), bool), ~ended[:-1]]))
    e = jnp.sum(usable.astype(jnp.int32)) - 1
    return jnp.minimum(m_star - 1, e).astype(jnp.int32)


class Chain(NamedTuple):
    """A resampled chain: ``inputs [W + 1, P]`` (``x'_0 .. x'_W``),
    ``actions [W, A]`` and ``log_probs [W]`` (of ``a'_0 .. a'_{W-1}``)."""

    inputs: jax.Array
    actions: jax.Array
    log_probs: jax.Array


def chain(actor: Callable, inputs: ChainInputs, noise: jax.Array, width: int) -> Chain:
    """The resampled chain of one window (module docstring).

    ``actor(x [P]) -> (mean, log_std)``; ``noise [W, A]`` standard normal,
    ``a'_i = tanh(mean + std noise_i)``; ``width``: the age one-hots'.
    ``x'_{i+1}``'s buffer is ``next_hist_i`` with its last ``i + 1`` rows
    replaced by ``a'_0 .. a'_i``.
    """
    w, k = noise.shape[0], inputs.hist0.shape[0]
    x = augment(inputs.obs0, {"action_history": inputs.hist0, "obs_age": inputs.age0,
                              "obs_action_age": inputs.action_age0}, width)
    xs, actions, log_probs = [x], [], []
    for i in range(w):
        mean, log_std = actor(x)
        a, log_prob = action_from_noise(mean, log_std, noise[i])
        actions.append(a)
        log_probs.append(log_prob)
        redrawn = jnp.stack(actions)  # a'_0 .. a'_i
        buffer = inputs.next_hist[i].at[k - (i + 1):].set(redrawn)
        x = augment(inputs.next_obs[i], {"action_history": buffer,
                                         "obs_age": inputs.next_age[i],
                                         "obs_action_age": inputs.next_action_age[i]}, width)
        xs.append(x)
    return Chain(jnp.stack(xs), jnp.stack(actions), jnp.stack(log_probs))


def discounts(h: jax.Array, w: int, gamma: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(gamma^j [j <= h] for j < w, gamma^(h+1))``: the weights of the
    window's rewards and of the bootstrap."""
    j = jnp.arange(w, dtype=jnp.float32)
    return jnp.where(j <= h, gamma ** j, 0.0), gamma ** (h + 1).astype(jnp.float32)


def target(reward: jax.Array, log_probs: jax.Array, bootstrap_value: jax.Array,
           terminated_h: jax.Array, h: jax.Array, gamma: jax.Array,
           alpha: jax.Array) -> jax.Array:
    """``y = sum_{j<=h} gamma^j (r_j - alpha l_j) + gamma^(h+1) (1 - term_h) V'(x'_{h+1})``
    of one window: ``reward [W]``, ``log_probs [W]`` (``l_j``),
    ``bootstrap_value`` ``min_i V'_i(x'_{h+1})``."""
    weights, last = discounts(h, reward.shape[0], gamma)
    steps = zero_where_not(weights > 0, reward - alpha * log_probs)
    return jnp.sum(weights * steps) + last * (1.0 - terminated_h) * bootstrap_value


def actor_objective(log_probs: jax.Array, bootstrap_value: jax.Array, terminated_h: jax.Array,
                    h: jax.Array, gamma: jax.Array, alpha: jax.Array) -> jax.Array:
    """``sum_{j<=h} gamma^j (-alpha l_j) + gamma^(h+1) (1 - term_h) min_i V_i(x'_{h+1})``
    of one window: what the actor maximises (``L_pi`` is its negative mean)."""
    weights, last = discounts(h, log_probs.shape[0], gamma)
    return (jnp.sum(weights * zero_where_not(weights > 0, -alpha * log_probs))
            + last * (1.0 - terminated_h) * bootstrap_value)
