"""The delay distribution measured online: Dirichlet counts of packet delays.

Every packet that reaches its destination carries its send step, so its
delay is known on arrival. The delayed env reports those delays per step as
count vectors (``info["obs_arrivals"]`` and ``info["action_arrivals"]``,
:mod:`envs.delay`); this module turns them into a delay PMF, in the style of
optax (pure functions over a small state pytree, jittable and vmappable over
seeds):

    state = init(max_delay, prior=1.0)
    state = update(state, arrivals, forgetting=1.0)   # every step
    p = pmf(state)                                    # [max_delay + 1]

The model, per channel: delays are i.i.d. categorical over ``0..K``
(``K = max_delay``) with an unknown PMF ``theta`` and a symmetric Dirichlet
prior ``Dir(a, ..., a)`` (``a = prior``). After counts ``n_k`` the posterior
is ``Dir(a + n_0, ..., a + n_K)``, whose mean is

    p_k = (a + n_k) / ((K + 1) a + sum_j n_j).

``update`` adds a step's counts, ``n <- f n + arrivals``: ``f = forgetting
= 1`` keeps every count (the estimate converges to the sampling PMF);
``f < 1`` weighs a count ``s`` updates old by ``f^s`` (an effective memory
of about ``1 / (1 - f)`` updates), so the estimate tracks a delay that
drifts. Only the counts are forgotten, not the prior.

Delays above ``K`` are counted in the last bin, ``K``: a window of ``K + 1``
offsets cannot tell them apart, and the learner's value correction treats
its last offset as "K or later" (the same folding as :func:`total_pmf`).

The learner needs the *total* delay (observation delay + action delay):
:func:`total_pmf` convolves the two channels' posterior means (independent
channels, the same assumption the env makes) and truncates the sum at
``K``, folding the mass of every total above ``K`` into offset ``K``.

Loss: a packet that never arrives is counted, when the env reports it lost
(``info["obs_lost"]``, ``info["action_lost"]``), in the last bin, "K or
later" (:func:`with_lost`): the agent then acts on an older packet, as after
a delay past the window.

Censoring: packets in flight when an episode resets are lost (the env
resets its queues), and those are the long delays more often than the
short ones; over episodes of length ``T`` a delay ``d`` loses about
``d / T`` of its packets, a small bias toward short delays (docs/design.md
gives its size on pendulum).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dadac_jax.core.validation import check_int, check_number

__all__ = ["EstimatorState", "ChannelEstimates", "init", "update", "pmf", "fold", "total_pmf",
           "init_channels", "update_channels", "with_lost", "mean_delay", "total_variation", "check_forgetting",
           "check_prior"]


class EstimatorState(NamedTuple):
    """One channel's delay counts.

    Attributes:
      counts: float32 ``[K + 1]``, the (forgotten) counts ``n_k`` of delay ``k``.
      prior: float32 scalar, the Dirichlet concentration ``a`` of every bin.
    """

    counts: jax.Array
    prior: jax.Array


class ChannelEstimates(NamedTuple):
    """The two channels of a delayed env: observation and action packets."""

    obs: EstimatorState
    action: EstimatorState


def check_prior(prior) -> float:
    """``prior`` as a float; a ValueError naming it unless it is finite and > 0."""
    return float(check_number("delay prior (a Dirichlet concentration)", prior, low=0.0))


def check_forgetting(forgetting) -> float:
    """``forgetting`` as a float; a ValueError naming it unless it is in (0, 1]."""
    return float(check_number("delay forgetting", forgetting, low=0.0, high=1.0))


def init(max_delay: int, prior=1.0) -> EstimatorState:
    """No counts yet: :func:`pmf` is the prior's mean, uniform over ``0..max_delay``.

    ``prior`` may be a traced scalar (for ``vmap`` over priors); a Python
    number is checked (> 0), as is ``max_delay`` (an int >= 0).
    """
    k = check_int("max_delay", max_delay, minimum=0)
    if isinstance(prior, (int, float)):
        check_prior(prior)
    return EstimatorState(jnp.zeros((k + 1,), jnp.float32), jnp.asarray(prior, jnp.float32))


def fold(counts: jax.Array, max_delay: int) -> jax.Array:
    """A count (or probability) vector over delays ``0..n-1`` as one over
    ``0..max_delay``: entries above ``max_delay`` added to the last, a
    shorter vector padded with zeros. Static shapes; leading axes kept."""
    counts = jnp.asarray(counts)
    k1 = int(max_delay) + 1
    n = counts.shape[-1]
    if n <= k1:
        pad = [(0, 0)] * (counts.ndim - 1) + [(0, k1 - n)]
        return jnp.pad(counts, pad)
    tail = jnp.sum(counts[..., k1 - 1:], axis=-1, keepdims=True)
    return jnp.concatenate([counts[..., :k1 - 1], tail], axis=-1)


def update(state: EstimatorState, arrivals: jax.Array, forgetting=1.0) -> EstimatorState:
    """``counts <- forgetting * counts + arrivals``.

    ``arrivals``: the packets that arrived, counted by delay (any length:
    delays above ``max_delay`` go to the last bin, :func:`fold`); sum over
    envs first to update once for all of them. ``forgetting`` in ``(0, 1]``
    (checked when a Python number) discounts the old counts once per call.
    """
    if isinstance(forgetting, (int, float)):
        check_forgetting(forgetting)
    k = state.counts.shape[-1] - 1
    new = fold(jnp.asarray(arrivals, jnp.float32), k)
    return state._replace(counts=jnp.asarray(forgetting, jnp.float32) * state.counts + new)


def with_lost(arrivals, lost, max_delay: int):
    """A step's ``arrivals`` (counts by delay, ``[..., n]``) and ``lost``
    (the packets found lost, ``[...]``; None: a channel without loss) as one
    count vector whose last entry, past ``max_delay``, holds the lost ones:
    :func:`update` folds it into the last bin, "K or later", where a packet
    that never arrives belongs (as ``dadac_jax.core.delays.with_loss``)."""
    if lost is None:
        return arrivals
    arrivals = jnp.asarray(arrivals)
    n = max(arrivals.shape[-1], int(max_delay) + 1)
    pad = [(0, 0)] * (arrivals.ndim - 1) + [(0, n - arrivals.shape[-1])]
    return jnp.concatenate([jnp.pad(arrivals, pad),
                            jnp.asarray(lost, arrivals.dtype)[..., None]], axis=-1)


def pmf(state: EstimatorState) -> jax.Array:
    """The posterior mean ``(a + n_k) / ((K + 1) a + sum_j n_j)``, ``[K + 1]``."""
    alpha = state.counts + state.prior
    return alpha / jnp.sum(alpha)


def total_pmf(obs: EstimatorState, action: EstimatorState) -> jax.Array:
    """The total-delay PMF ``[K + 1]`` of two channels' estimates (the same
    ``K``): ``P(d_o + d_a = k) = sum_j p_o[j] p_a[k - j]`` for ``k < K`` and
    ``P(d_o + d_a >= K)`` at ``K`` (every longer total folded into the
    window's last offset)."""
    p_o, p_a = pmf(obs), pmf(action)
    k1 = p_o.shape[-1]
    full = jnp.convolve(p_o, p_a)  # [2K + 1]
    return fold(full, k1 - 1)


def init_channels(max_delay: int, prior=1.0) -> ChannelEstimates:
    """:func:`init` for both channels."""
    return ChannelEstimates(init(max_delay, prior), init(max_delay, prior))


def update_channels(state: ChannelEstimates, obs_arrivals, action_arrivals,
                    forgetting=1.0) -> ChannelEstimates:
    """:func:`update` of both channels."""
    return ChannelEstimates(update(state.obs, obs_arrivals, forgetting),
                            update(state.action, action_arrivals, forgetting))


def mean_delay(p) -> jax.Array:
    """``sum_k k p_k`` of a PMF over ``0..K`` (leading axes kept)."""
    p = jnp.asarray(p)
    return jnp.sum(p * jnp.arange(p.shape[-1], dtype=p.dtype), axis=-1)


def total_variation(p, q) -> np.ndarray:
    """``1/2 sum_k |p_k - q_k|`` of two PMFs over ``0..K`` (numpy, float64;
    leading axes kept; the shorter one padded with zeros)."""
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    n = max(p.shape[-1], q.shape[-1])
    pad = lambda x: np.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, n - x.shape[-1])])  # noqa: E731
    return 0.5 * np.sum(np.abs(pad(p) - pad(q)), axis=-1)
