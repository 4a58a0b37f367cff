"""Estimators of the value-corrected target (docs/design.md sections 4.3 and 4.8).

An update's target mixes one-step targets over the offsets of a window
with the offset weights ``w`` (:func:`dadac_jax.agent.targets.offset_weights`).
A :class:`TargetEstimator`, chosen once by :func:`make_estimator`, says which
*entries* per sample the loss sees and where the target networks run:

* :func:`exact`: every offset of the window on the PMF's support;
* :func:`sampled_offsets` (``offset_samples=M``): ``M`` offsets drawn per
  window from its weights (:func:`draw_offsets`), each weighted ``sum(w) / M``;
* :func:`segments` (``segment_length=L``): samples are segments of
  ``L + W - 1`` consecutive transitions; the target networks run once per
  position and window ``i`` of a segment reads positions ``i .. i + W - 1``.

Shapes: ``B`` windows of ``W`` offsets (``S`` of them on the PMF's support),
``E`` entries per window, observation size ``O``, actor-input size ``P``,
action size ``A``.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from dadac_jax.agent import baselines
from dadac_jax.agent import replay as replay_lib
from dadac_jax.agent import targets
from dadac_jax.agent.targets import zero_where_not
from dadac_jax.core.types import Batch
from dadac_jax.core.validation import check_int

__all__ = [
    "TargetOffsets",
    "make_target_offsets",
    "PreparedBatch",
    "TargetEstimator",
    "draw_offsets",
    "on_window",
    "exact",
    "sampled_offsets",
    "segments",
    "make_estimator",
]


class TargetOffsets(NamedTuple):
    """The offsets a target mixes (numpy and Python values, nothing traced).

    Attributes:
      pmf: float32 ``[W]``, the offset PMF of the target (the total-delay
        PMF with value correction, else one-hot at 0).
      support: the offsets with ``p_k > 0``: a slice when contiguous, else
        an int array (the target networks run on these only).
      full_support: every offset has ``p_k > 0``.
      discount_mode: ``"one"`` or ``"offset"`` (:mod:`dadac_jax.agent.targets`).
    """

    pmf: np.ndarray
    support: Any
    full_support: bool
    discount_mode: str

    @property
    def window(self) -> int:
        return int(self.pmf.shape[0])


def make_target_offsets(pmf, discount_mode: str) -> TargetOffsets:
    """The :class:`TargetOffsets` of an offset PMF (a vector whose entries sum to 1)."""
    pmf = np.asarray(pmf, np.float32)
    targets.check_discount_mode(discount_mode)
    support = np.nonzero(pmf > 0)[0]
    full_support = len(support) == pmf.shape[0]
    if support[-1] - support[0] + 1 == len(support):  # contiguous: slices, not gathers
        support = slice(int(support[0]), int(support[-1]) + 1)
    return TargetOffsets(pmf, support, bool(full_support), discount_mode)


class PreparedBatch(NamedTuple):
    """What the targets need of one batch, at the loss's entries.

    ``weights [B, E]`` (the loss's weight of each entry) and ``valid [B]``,
    ``reward [B, E]``, and the target networks' inputs ``next_obs [.., O]``,
    ``next_input [.., P]`` (the actor's input at each next observation) and
    ``noise [.., A]`` (standard normal, for ``a'``): ``[B, S]`` on the PMF's
    support (exact), ``[B, M]`` at the draws, or ``[B / L, L + W - 1]`` at
    the positions of each segment. Every entry whose weight is 0 is zeroed,
    and so is every unwritten segment position. With draws,
    ``terminated [B, M]`` and ``offsets [B, M]`` (int32) give each draw's
    end flag and offset (None otherwise: the entries are the window's
    positions).
    """

    weights: jax.Array
    valid: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    next_input: jax.Array
    noise: jax.Array
    terminated: Optional[jax.Array] = None
    offsets: Optional[jax.Array] = None


class TargetEstimator(NamedTuple):
    """One estimator of the target (:func:`make_estimator` chooses it).

    Attributes:
      name: ``"exact"``, ``"sampled_offsets"`` or ``"segments"``.
      offsets: the :class:`TargetOffsets`.
      segment_length: windows per sample, ``L`` (1 but for segments).
      prepare: ``prepare(view, key, action_size, pmf=None) ->``
        :class:`PreparedBatch`: the offset weights and the target networks'
        inputs of a :class:`~dadac_jax.agent.baselines.CriticView`, the
        noise for ``a'`` drawn from ``key``; ``pmf``: a traced offset PMF
        ``[W]`` in place of ``offsets.pmf`` (an estimated delay; the
        offsets then have a full support).
      entry_values: ``entry_values(x) -> [B, E, ...]``: the target networks'
        outputs ``x`` (at the prepared inputs) at the loss's entries.
      entry_targets: ``entry_targets(prep, terminated, gamma) -> one_step``
        with ``one_step(next_value [B, E]) -> [B, E]``, the one-step target
        ``r + g_k (1 - term) next_value`` of every entry (``g_k`` of its
        offset, by ``offsets.discount_mode``); ``terminated [B, W]``: the
        windows' flags.
      windows: ``windows(batch) -> Batch``: the ``B`` windows a batch holds.
    """

    name: str
    offsets: TargetOffsets
    segment_length: int
    prepare: Callable
    entry_values: Callable
    entry_targets: Callable
    windows: Callable


def draw_offsets(key: jax.Array, weights: jax.Array,
                 num_samples: int) -> tuple[jax.Array, jax.Array]:
    """``M`` offsets of one window drawn from its offset weights ``w [W]``.

    ``k_j ~ w / sum(w)`` independently for ``j < M`` (with replacement), each
    draw weighted ``sum(w) / M``. For any per-offset quantity ``f``,

        E[sum_j (sum(w) / M) f(k_j)] = M (sum(w) / M) sum_k (w_k / sum(w)) f(k)
                                     = sum_k w_k f(k),

    so a loss that is linear in the offset weights gets an unbiased
    estimate of its exact value and gradient. Both critic losses are (given
    the targets, which carry no gradient): the DSAC-T surrogate is
    ``sum_k w_k l_k(theta)`` (:func:`dadac_jax.agent.losses.dsac_t_loss`), and the
    expected-value loss ``1/2 (Q - sum_k w_k y_k)^2`` has the gradient
    ``(Q - sum_k w_k y_k) dQ/dtheta``, linear in ``w`` (its value, not its
    gradient, is biased by the draws' variance). The target networks' own
    noise is drawn per draw, as the exact estimator draws it per offset.

    A window without weight (``sum(w) = 0``, a sample left out of the loss)
    draws offset 0 with weight 0.

    Returns ``(offsets int32 [M], draw weights float32 [M])``.
    """
    m = check_int("num_samples", num_samples)
    used = weights > 0
    total = jnp.sum(weights)
    logits = jnp.where(used, jnp.log(jnp.where(used, weights, 1.0)), -jnp.inf)
    k = jax.random.categorical(key, logits, shape=(m,))
    k = jnp.where(total > 0, k, 0).astype(jnp.int32)
    return k, jnp.full((m,), total / m, jnp.float32)


def on_window(offsets: TargetOffsets, x: jax.Array) -> jax.Array:
    """``[B, S, ...]`` values on the support -> ``[B, W, ...]`` (0 elsewhere)."""
    if offsets.full_support:
        return x
    out = jnp.zeros((x.shape[0], offsets.window) + x.shape[2:], x.dtype)
    return out.at[:, offsets.support].set(x)


def _window_weights(offsets: TargetOffsets, windows: Batch,
                    pmf=None) -> tuple[jax.Array, jax.Array]:
    """``(w [B, W], valid [B])`` of :func:`dadac_jax.agent.targets.offset_weights`
    per window: ``w_k = p_k v_k / sum_j p_j v_j`` with ``v_k`` = "no episode
    end before offset ``k`` and ``t..t+k`` written"."""
    pmf = jnp.asarray(offsets.pmf if pmf is None else pmf)
    return jax.vmap(lambda te, tr, m: targets.offset_weights(pmf, te, tr, in_buffer=m))(
        windows.terminated, windows.truncated, windows.mask)


def _window_targets(offsets: TargetOffsets):
    """``entry_targets`` when the entries are the window's offsets:
    :func:`dadac_jax.agent.targets.offset_targets` per window."""
    def entry_targets(prep: PreparedBatch, terminated: jax.Array, gamma: jax.Array) -> Callable:
        return lambda v: jax.vmap(targets.offset_targets, in_axes=(0, 0, 0, None, None))(
            prep.reward, v, terminated, gamma, offsets.discount_mode)
    return entry_targets


def _identity(batch: Batch) -> Batch:
    return batch


def _prepare_window(offsets: TargetOffsets, view: baselines.CriticView, key: jax.Array,
                    action_size: int, pmf: Optional[jax.Array] = None) -> PreparedBatch:
    """The ``prepare`` of :func:`exact`: the entries are the window's offsets,
    the networks' inputs those on the support.

    Positions with ``w_k = 0`` may hold anything (an unwritten slot, the
    next episode) and are zeroed. The noise is drawn for the whole window,
    then cut to the support, so skipping ``p_k = 0`` offsets changes no
    number.
    """
    batch = view.critic
    weights, valid = _window_weights(offsets, batch, pmf)
    used = weights > 0  # [B, W]
    on_support = lambda x: x if offsets.full_support else x[:, offsets.support]  # noqa: E731
    return PreparedBatch(
        weights=weights, valid=valid,
        reward=zero_where_not(used, batch.reward),
        next_obs=on_support(zero_where_not(used, batch.next_obs)),
        next_input=on_support(zero_where_not(used, view.next_actor_input)),
        noise=on_support(jax.random.normal(key, batch.reward.shape + (action_size,))),
    )


def exact(offsets: TargetOffsets) -> TargetEstimator:
    """The exact correction: the loss's entries are the window's offsets and
    the target networks run on every offset of the PMF's support."""
    return TargetEstimator("exact", offsets, 1, functools.partial(_prepare_window, offsets),
                           lambda x: on_window(offsets, x), _window_targets(offsets), _identity)


def _prepare_draws(offsets: TargetOffsets, num_samples: int, view: baselines.CriticView,
                   key: jax.Array, action_size: int,
                   pmf: Optional[jax.Array] = None) -> PreparedBatch:
    """The ``prepare`` of :func:`sampled_offsets`: the entries at ``M`` draws
    per window, the noise for ``a'`` drawn per draw."""
    batch = view.critic
    weights, valid = _window_weights(offsets, batch, pmf)
    k_draw, k_noise = jax.random.split(key)
    b, m = weights.shape[0], num_samples
    drawn, draw_w = jax.vmap(lambda k, w: draw_offsets(k, w, m))(
        jax.random.split(k_draw, b), weights)
    used = draw_w > 0  # [B, M]
    at_draws = lambda x: zero_where_not(used, x[jnp.arange(b)[:, None], drawn])  # noqa: E731
    return PreparedBatch(
        weights=draw_w, valid=valid, reward=at_draws(batch.reward),
        next_obs=at_draws(batch.next_obs), next_input=at_draws(view.next_actor_input),
        noise=jax.random.normal(k_noise, (b, m, action_size)),
        terminated=at_draws(batch.terminated), offsets=drawn)


def sampled_offsets(offsets: TargetOffsets, num_samples: int) -> TargetEstimator:
    """``M = num_samples`` entries per window at offsets drawn from its
    weights (:func:`draw_offsets`, keys split from the ``prepare`` key),
    each weighted ``sum(w) / M``: an unbiased estimate of the exact critic
    gradient. Each draw is discounted by its own offset's ``g_k``."""
    m = check_int("offset_samples", num_samples)

    def entry_targets(prep: PreparedBatch, terminated: jax.Array, gamma: jax.Array) -> Callable:
        del terminated  # each draw's own flag is prep.terminated
        discount = targets.offset_discounts(offsets.window - 1, gamma,
                                            offsets.discount_mode)[prep.offsets]
        return lambda v: targets.one_step_target(prep.reward, v, prep.terminated, discount)

    prepare = functools.partial(_prepare_draws, offsets, m)
    return TargetEstimator("sampled_offsets", offsets, 1, prepare, lambda x: x, entry_targets,
                           _identity)


def _prepare_segments(offsets: TargetOffsets, view: baselines.CriticView, key: jax.Array,
                      action_size: int, pmf: Optional[jax.Array] = None) -> PreparedBatch:
    """The ``prepare`` of :func:`segments`: the windows' weights and rewards,
    the networks' inputs at every written position of every segment."""
    seg = view.critic
    windows = replay_lib.segment_windows(seg, offsets.window)
    weights, valid = _window_weights(offsets, windows, pmf)
    return PreparedBatch(
        weights=weights, valid=valid, reward=zero_where_not(weights > 0, windows.reward),
        next_obs=zero_where_not(seg.mask, seg.next_obs),
        next_input=zero_where_not(seg.mask, view.next_actor_input),
        noise=jax.random.normal(key, seg.reward.shape + (action_size,)))


def segments(offsets: TargetOffsets, length: int) -> TargetEstimator:
    """Samples are segments of ``L = length`` consecutive windows,
    ``L + W - 1`` transitions (``Replay.sample_segments``); the target
    networks run once per written position and window ``i`` of a segment
    reads positions ``i .. i + W - 1``
    (:func:`dadac_jax.agent.replay.windows_of_positions`); the loss sees the
    ``B`` windows (:func:`dadac_jax.agent.replay.segment_windows`)."""
    length = check_int("segment_length", length)
    window = offsets.window
    return TargetEstimator(
        "segments", offsets, length, functools.partial(_prepare_segments, offsets),
        lambda x: replay_lib.windows_of_positions(x, length, window), _window_targets(offsets),
        lambda batch: replay_lib.segment_windows(batch, window))


def make_estimator(offsets: TargetOffsets, offset_samples: Optional[int] = None,
                   segment_length: int = 1) -> TargetEstimator:
    """The estimator of ``LearnerConfig``'s ``offset_samples`` and
    ``segment_length``: :func:`segments` when ``segment_length > 1``, else
    :func:`sampled_offsets` when ``offset_samples`` is given, else :func:`exact`."""
    check_int("offset_samples", offset_samples, allow_none=True)
    if check_int("segment_length", segment_length) > 1:
        return segments(offsets, segment_length)
    if offset_samples is not None:
        return sampled_offsets(offsets, offset_samples)
    return exact(offsets)
