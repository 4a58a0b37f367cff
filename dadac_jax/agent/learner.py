"""The DADAC learner and its three ablations, as one code path.

``make_learner(config, obs_size, action_size, delay)`` returns a
:class:`Learner` of pure functions:

    state = learner.init(key)                         # LearnerState
    state, metrics = learner.update(state, batch, key)  # one critic update
    action = learner.act(state.params, obs, key)      # [..., O] -> [..., A]

Nothing inside is jitted, vmapped or sharded: the caller decides (``update``
and ``act`` are jittable and vmappable over seeds; ``init`` too).

The four variants (docs/design.md section 4) differ only in two switches:

| algo     | critic                      | PMF in the target      | window |
|----------|-----------------------------|------------------------|--------|
| "sac"    | twin expected-value Q       | one-hot at 0           | 1      |
| "sac_vc" | twin expected-value Q       | total-delay PMF        | K + 1  |
| "dsac"   | twin Gaussian (DSAC-T loss) | one-hot at 0           | 1      |
| "dadac"  | twin Gaussian (DSAC-T loss) | total-delay PMF        | K + 1  |

One update, for a batch of windows ``t .. t+W-1`` (``W = window``), is made
of the module's named pure functions (``make_learner`` only assembles them,
with the static :class:`TargetSpec` of its targets):

1. :func:`prepare_batch`: offset weights ``w [B, W]`` and a per-sample
   ``valid`` flag (:func:`dadac_jax.agent.targets.offset_weights`, episode ends
   and buffer mask), the target networks' inputs on the PMF's support
   (a :class:`PreparedBatch`);
2. :func:`target_values`: ``a'_k ~ pi(.|next_obs_{t+k})`` and the target twin
   critic at every offset, all offsets at once (the MLPs see one
   ``[B * W, ...]`` matmul per layer);
3. :func:`critic_targets`: mean targets ``y_k`` (and DSAC-T's sampled-return
   targets ``z_k``), the per-offset maths ``jax.vmap``-ed over samples;
4. :func:`critic_loss` (DSAC-T or expected-value) on ``Q(obs_t, action_t)``,
   computed once per sample, masked mean over samples with a valid offset,
   and one :func:`adam_step` (steps 3-4 together: :func:`critic_update`);
5. every ``policy_delay``-th call (``step % policy_delay == policy_delay - 1``,
   via ``lax.cond``): actor and temperature steps on ``obs_t`` and a Polyak
   update of the target critic (so the ``policy_delay`` critic updates of a
   cycle share one actor, temperature and target critic; ``update_cycle``
   uses that to batch their target networks): :func:`policy_update`, with
   the actor's loss :func:`policy_loss`.

Which critic, target and inputs an ``algo`` uses is its row of the
algorithm table, :mod:`dadac_jax.agent.algorithms`.

Two cheaper estimators of the value-corrected target (dadac, sac_vc), static
switches of :class:`LearnerConfig` (docs/design.md section 4.8):

* ``offset_samples=M``: step 1 draws ``M`` offsets per window from its
  offset weights (:func:`draw_offsets`, each weighted ``sum(w) / M``) and
  steps 2-4 run on those entries only: an unbiased estimate of the exact
  critic gradient, whose losses are linear in the weights;
* ``segment_length=L``: ``update`` takes ``B / L`` *segments* of ``L + W - 1``
  consecutive transitions (``Replay.sample_segments``); step 2 runs once per
  position and window ``i`` of a segment reads positions ``i .. i + W - 1``
  (:func:`entry_values`); steps 3-5 see the ``B`` windows
  (:func:`dadac_jax.agent.replay.segment_windows`).

None and 1 are the exact correction, the same program as before they existed.

The PMF itself is a constant of the program (``delay_model="known"``) or
traced data (``delay_model="estimated"``): ``LearnerState.pmf [K + 1]``
with ``K = config.max_delay``, which the caller replaces between updates
(the trainer does, from the delays it measures,
:mod:`dadac_jax.agent.delay_estimation`); the window and the support are then
every offset ``0..K``, and offsets of weight 0 cost what the others do.

Hyperparameters that may change without recompiling (learning rates,
``gamma``, ``tau``, ``tau_b``, target entropy) live in ``state.hparams`` as
float32 scalars: replace them for a sweep, or ``vmap`` ``init`` over
different :class:`Hyperparams`. Shapes (network sizes, window) and modes are
static fields of :class:`LearnerConfig`.

The baselines (docs/design.md section 5, :mod:`dadac_jax.agent.baselines`) run the same
code with expected-value critics and a one-step target, on the *critic view*
of the batch their module defines:

| algo            | actor input                 | critic state               | window |
|-----------------|-----------------------------|----------------------------|--------|
| "state_aug_mlp" | obs + last K actions sent   | true (undelayed) obs       | 1      |
| "bpql"          | obs + last d actions sent   | obs delivered d steps later | d + 1 |

Their inputs come from the env's ``info`` through replay: ``replay_fields``
names the fields the replay must store as ``Batch.extras`` and
``action_history`` how many past actions the env must keep in ``info``.
For the other algorithms these are hooks: the actor's input is
``policy_input(obs, info)`` (default: ``obs``) where ``info`` is the dict of
extras of the same transition (for ``next_obs`` the learner passes the
extras stored as ``"next_<name>"`` under ``<name>``, when present).
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dadac_jax.agent import algorithms, baselines
from dadac_jax.core import env_info
from dadac_jax.core import delays as delays_lib
from dadac_jax.agent import losses
from dadac_jax.agent import replay as replay_lib
from dadac_jax.agent import targets
from dadac_jax.agent.learner_config import Hyperparams, LearnerConfig
from dadac_jax.agent.networks import CriticOutput, TanhGaussianActor, TwinCritic, action_from_noise, deterministic_action
from dadac_jax.core.types import Batch
from dadac_jax.core.validation import check_int

__all__ = [
    "ALGOS",
    "ALGO_DESCRIPTIONS",
    "LearnerConfig",
    "Hyperparams",
    "Params",
    "PolicyMetrics",
    "LearnerState",
    "Learner",
    "make_learner",
    "default_policy_input",
    "TargetSpec",
    "make_target_spec",
    "PreparedBatch",
    "prepare_batch",
    "draw_offsets",
    "on_window",
    "entry_values",
    "TargetValues",
    "target_values",
    "CriticTargets",
    "critic_targets",
    "CriticStats",
    "critic_loss",
    "policy_loss",
    "critic_view",
    "UpdateSpec",
    "critic_update",
    "policy_update",
    "adam_step",
]

#: Valid ``LearnerConfig.algo`` values: the rows of :mod:`dadac_jax.agent.algorithms`.
ALGOS = algorithms.ALGOS
#: One line per algorithm, for ``--list`` and help texts.
ALGO_DESCRIPTIONS = {a.name: a.description for a in algorithms.ALGORITHMS.values()}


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
        ``config.target_policy``, else None (no leaves: a state without
        a target policy has the same leaves as before the option existed).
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


def default_policy_input(obs: jax.Array, info: Mapping[str, jax.Array]) -> jax.Array:
    """The actor acts on the raw delayed observation."""
    del info
    return obs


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
        the whole cycle; the same maths. On the 2-core CPU it measured a few
        per cent faster for sac/dsac (window 1) and slower for K = 10
        windows (bigger target matmuls, no gain): use ``update`` there.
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
      window: ``K + 1`` for value-correction variants, ``d + 1`` for bpql, 1
        for sac/dsac/state_aug_mlp; the
        replay must sample windows at least this long.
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


def adam_step(params, grads, opt_state, lr, optimizer):
    """One Adam step with a traced learning rate: ``p - lr * adam(g)``.

    (``optax.inject_hyperparams(optax.adam)`` would do the same maths, but
    its state holds the learning rate and a count beside the moments: a
    checkpoint written before would no longer restore. The traced rate
    lives in ``LearnerState.hparams`` instead.)
    """
    direction, opt_state = optimizer.update(grads, opt_state, params)
    params = jax.tree.map(lambda p, d: p - lr * d, params, direction)
    return params, opt_state


def _zero_where_not(keep: jax.Array, x: jax.Array) -> jax.Array:
    """``x`` where ``keep`` (broadcast over trailing axes), else 0."""
    keep = keep.reshape(keep.shape + (1,) * (x.ndim - keep.ndim))
    return jnp.where(keep, x, jnp.zeros((), x.dtype))


def _extras_at(extras: Mapping[str, jax.Array], position, nxt: bool) -> dict:
    """Extras of one window position (every position when None), as the
    actor's input reads them at the state (``nxt=False``) or at the next
    observation (each field replaced by its next value,
    :func:`dadac_jax.core.env_info.at_next`)."""
    take = (lambda v: v) if position is None else (lambda v: v[:, position])
    chosen = env_info.at_next(extras) if nxt else env_info.at_state(extras)
    return {k: take(v) for k, v in chosen.items()}


# --------------------------------------------------------------------------
# The update's parts, as pure functions of explicit inputs. ``B`` samples,
# windows of ``W`` offsets (``S`` of them on the PMF's support), observation
# size ``O``, actor-input size ``P``, action size ``A``.
# --------------------------------------------------------------------------


class TargetSpec(NamedTuple):
    """The static shape of the targets (numpy and Python values, no arrays
    to trace).

    Attributes:
      pmf: float32 ``[W]``, the offset PMF of the target (the total-delay
        PMF with value correction, else one-hot at 0).
      support: the offsets with ``p_k > 0``: a slice when contiguous, else
        an int array (the target networks run on these only).
      full_support: every offset has ``p_k > 0``.
      discount_mode: ``"one"`` or ``"offset"`` (:mod:`dadac_jax.agent.targets`).
      offset_samples: ``M`` offsets drawn per window (:func:`draw_offsets`),
        or None: every offset on the support (the exact correction).
      segment_length: ``L`` windows per segment of consecutive transitions
        (:func:`dadac_jax.agent.replay.segment_windows`); 1: one window per sample.
    """

    pmf: np.ndarray
    support: Any
    full_support: bool
    discount_mode: str
    offset_samples: Optional[int] = None
    segment_length: int = 1

    @property
    def window(self) -> int:
        return int(self.pmf.shape[0])

    @property
    def span(self) -> int:
        """Transitions per sample: ``window``, or ``L + window - 1`` per segment."""
        return self.window + self.segment_length - 1


def make_target_spec(pmf, discount_mode: str, offset_samples: Optional[int] = None,
                     segment_length: int = 1) -> TargetSpec:
    """The :class:`TargetSpec` of an offset PMF (a vector whose entries sum to 1)."""
    pmf = np.asarray(pmf, np.float32)
    targets.check_discount_mode(discount_mode)
    check_int("offset_samples", offset_samples, allow_none=True)
    check_int("segment_length", segment_length)
    support = np.nonzero(pmf > 0)[0]
    full_support = len(support) == pmf.shape[0]
    if support[-1] - support[0] + 1 == len(support):  # contiguous: slices, not gathers
        support = slice(int(support[0]), int(support[-1]) + 1)
    return TargetSpec(pmf, support, bool(full_support), discount_mode, offset_samples,
                      int(segment_length))


class PreparedBatch(NamedTuple):
    """Step 1 of an update: what the targets need of one batch.

    The loss's *entries* per sample: the window's ``W`` offsets (exact, and
    segments), or its ``M`` drawn offsets (``offset_samples``).

    ``weights [B, E]`` (the loss's weight of each entry: the offset weights
    of :func:`dadac_jax.agent.targets.offset_weights`, or :func:`draw_offsets`'s)
    and ``valid [B]``, ``reward [B, E]``, and the target networks' inputs
    ``next_obs [.., O]``, ``next_input [.., P]`` (the actor's input at each
    next observation) and ``noise [.., A]`` (standard normal, for ``a'``):
    ``[B, S]`` on the PMF's support (exact), ``[B, M]`` at the draws, or
    ``[B / L, L + W - 1]`` at the positions of each segment. Every entry
    whose weight is 0 is zeroed, and so is every unwritten segment position.
    With draws, ``terminated [B, M]`` and ``offsets [B, M]`` (int32) give
    each draw's end flag and offset (None otherwise: the entries are the
    window's positions).
    """

    weights: jax.Array
    valid: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    next_input: jax.Array
    noise: jax.Array
    terminated: Optional[jax.Array] = None
    offsets: Optional[jax.Array] = None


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
    noise is drawn per draw, as the exact path draws it per offset.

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


def _window_weights(spec: TargetSpec, windows: Batch, pmf=None) -> tuple[jax.Array, jax.Array]:
    pmf = jnp.asarray(spec.pmf if pmf is None else pmf)
    return jax.vmap(lambda te, tr, m: targets.offset_weights(pmf, te, tr, in_buffer=m))(
        windows.terminated, windows.truncated, windows.mask)


def prepare_batch(spec: TargetSpec, view: baselines.CriticView, key: jax.Array,
                  action_size: int, pmf: Optional[jax.Array] = None) -> PreparedBatch:
    """Offset weights and the target networks' inputs of one batch.

    ``w_k = p_k v_k / sum_j p_j v_j`` with ``v_k`` = "no episode end before
    offset ``k`` and ``t..t+k`` written"; positions with ``w_k = 0`` may
    hold anything (an unwritten slot, the next episode) and are zeroed so
    that not even a NaN reaches a gradient (a masked-out NaN still poisons
    backprop through a net). The noise is drawn for the whole window, then
    cut to the support, so skipping ``p_k = 0`` offsets changes no number.

    With ``spec.offset_samples`` the entries are :func:`draw_offsets`'s
    draws (keys split from ``key``); with ``spec.segment_length > 1``
    ``view.critic`` holds segments (:func:`dadac_jax.agent.replay.segment_windows`
    gives their windows) and the networks' inputs are the segments'
    positions.

    ``pmf``: a traced offset PMF ``[W]`` in place of ``spec.pmf`` (an
    estimated delay; ``spec`` then has a full support).
    """
    if spec.segment_length > 1:
        return _prepare_segments(spec, view, key, action_size, pmf)
    batch = view.critic
    weights, valid = _window_weights(spec, batch, pmf)
    if spec.offset_samples is not None:
        return _prepare_draws(spec, view, weights, valid, key, action_size)
    used = weights > 0  # [B, W]
    on_support = lambda x: x if spec.full_support else x[:, spec.support]  # noqa: E731
    return PreparedBatch(
        weights=weights, valid=valid,
        reward=_zero_where_not(used, batch.reward),
        next_obs=on_support(_zero_where_not(used, batch.next_obs)),
        next_input=on_support(_zero_where_not(used, view.next_actor_input)),
        noise=on_support(jax.random.normal(key, batch.reward.shape + (action_size,))),
    )


def _prepare_draws(spec, view, weights, valid, key, action_size) -> PreparedBatch:
    """:func:`prepare_batch` at ``M`` drawn offsets per window."""
    batch = view.critic
    k_draw, k_noise = jax.random.split(key)
    b, m = weights.shape[0], spec.offset_samples
    offsets, draw_w = jax.vmap(lambda k, w: draw_offsets(k, w, m))(
        jax.random.split(k_draw, b), weights)
    used = draw_w > 0  # [B, M]
    at_draws = lambda x: _zero_where_not(used, x[jnp.arange(b)[:, None], offsets])  # noqa: E731
    return PreparedBatch(
        weights=draw_w, valid=valid, reward=at_draws(batch.reward),
        next_obs=at_draws(batch.next_obs), next_input=at_draws(view.next_actor_input),
        noise=jax.random.normal(k_noise, (b, m, action_size)),
        terminated=at_draws(batch.terminated), offsets=offsets)


def _prepare_segments(spec, view, key, action_size, pmf) -> PreparedBatch:
    """:func:`prepare_batch` on segments: the windows' weights and rewards,
    the networks' inputs at every written position of every segment."""
    seg = view.critic
    windows = replay_lib.segment_windows(seg, spec.window)
    weights, valid = _window_weights(spec, windows, pmf)
    return PreparedBatch(
        weights=weights, valid=valid, reward=_zero_where_not(weights > 0, windows.reward),
        next_obs=_zero_where_not(seg.mask, seg.next_obs),
        next_input=_zero_where_not(seg.mask, view.next_actor_input),
        noise=jax.random.normal(key, seg.reward.shape + (action_size,)))


def on_window(spec: TargetSpec, x: jax.Array) -> jax.Array:
    """``[B, S, ...]`` values on the support -> ``[B, W, ...]`` (0 elsewhere)."""
    if spec.full_support:
        return x
    out = jnp.zeros((x.shape[0], spec.window) + x.shape[2:], x.dtype)
    return out.at[:, spec.support].set(x)


def entry_values(spec: TargetSpec, x: jax.Array) -> jax.Array:
    """The target networks' outputs ``x`` (at :class:`PreparedBatch`'s
    network inputs) at the loss's entries, ``[B, E, ...]``: on the window
    (:func:`on_window`), as drawn, or from the shared segment positions
    (window ``i`` of a segment reads positions ``i .. i + W - 1``)."""
    if spec.segment_length > 1:
        return replay_lib.windows_of_positions(x, spec.segment_length, spec.window)
    if spec.offset_samples is not None:
        return x
    return on_window(spec, x)


class TargetValues(NamedTuple):
    """The target networks at ``a'_k ~ pi(.|s'_k)``: ``mean [..., 2]`` and
    ``std [..., 2]`` (None for an expected-value critic) of the twin heads,
    heads last, and the entropy term ``alpha log pi(a'_k|s'_k) [...]``."""

    mean: jax.Array
    std: Optional[jax.Array]
    entropy_term: jax.Array


def target_values(actor, critic, actor_params, target_critic_params, log_alpha: jax.Array,
                  next_input: jax.Array, next_obs: jax.Array, noise: jax.Array) -> TargetValues:
    """Step 2: ``a'_k = tanh(mu + sigma noise_k)`` from ``actor_params`` (the
    online or the target actor) and the target twin critic at ``(s'_k, a'_k)``.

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


class CriticTargets(NamedTuple):
    """Step 3: per-offset mean targets ``y [B, W]``, their PMF mix
    ``y_bar [B]`` and DSAC-T's sampled-return targets ``z [B, W]`` (None
    for an expected-value critic)."""

    y: jax.Array
    y_bar: jax.Array
    z: Optional[jax.Array]


def critic_targets(spec: TargetSpec, prep: PreparedBatch, terminated: jax.Array,
                   values: TargetValues, gamma: jax.Array, key: jax.Array,
                   distributional: bool) -> CriticTargets:
    """The targets of every offset.

    ``y_k = r_{t+k} + g_k (1 - term_{t+k}) (min_i mu'_i - alpha log pi)``,
    ``y_bar = sum_k w_k y_k``; with a distributional critic also
    ``z_k = r_{t+k} + g_k (1 - term_{t+k}) (mu'_* + sigma'_* clip(eps, -3, 3)
    - alpha log pi)`` from the head ``*`` with the smaller mean, ``eps ~ N(0, 1)``
    drawn from ``key`` (``g_k`` by ``spec.discount_mode``,
    :func:`dadac_jax.agent.targets.offset_targets`).
    """
    t_mean, ent = entry_values(spec, values.mean), entry_values(spec, values.entropy_term)
    t_std = None if values.std is None else entry_values(spec, values.std)
    mode = spec.discount_mode
    if prep.offsets is None:  # the entries are the window's offsets
        one_step = lambda v: jax.vmap(  # noqa: E731
            targets.offset_targets, in_axes=(0, 0, 0, None, None))(
                prep.reward, v, terminated, gamma, mode)
    else:  # each draw at its own offset's discount
        discount = targets.offset_discounts(spec.window - 1, gamma, mode)[prep.offsets]
        one_step = lambda v: targets.one_step_target(  # noqa: E731
            prep.reward, v, prep.terminated, discount)
    y = one_step(jnp.min(t_mean, axis=-1) - ent)
    y_bar = jnp.sum(jnp.where(prep.weights > 0, prep.weights * y, 0.0), axis=-1)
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
    """Step 4: the critic loss on ``Q(obs [B, O], action [B, A])``.

    Distributional (:func:`dadac_jax.agent.losses.dsac_t_loss`, per head and
    sample): ``b <- running mean of the batch-mean sigma``, ``omega <-
    running mean of the batch-mean sigma^2`` (rate ``tau_b``; set to the
    batch value when ``first``), then the DSAC-T surrogate over the offsets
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


def policy_loss(actor, critic, actor_params, critic_params, actor_input: jax.Array,
                obs: jax.Array, mask: jax.Array, alpha: jax.Array,
                key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Step 5's actor loss, ``mean_mask[alpha log pi(a|x) - min_i Q_i(s, a)]``
    with ``a ~ pi(.|x)`` reparameterised from ``key`` (``x = actor_input
    [B, P]``, ``s = obs [B, O]``; the critic held fixed). Returns the loss
    and ``log pi(a|x) [B]`` (no gradient) for the temperature loss."""
    critic_params = jax.lax.stop_gradient(critic_params)
    mean, log_std = actor.apply(actor_params, actor_input)
    a_new, log_prob = action_from_noise(mean, log_std, jax.random.normal(key, mean.shape))
    q = critic.apply(critic_params, obs, a_new).mean  # [2, B]
    loss = losses.masked_mean(losses.actor_loss(log_prob, jnp.min(q, axis=0), alpha), mask)
    return loss, jax.lax.stop_gradient(log_prob)


def critic_view(spec: algorithms.Algorithm, batch: Batch, history: int,
                policy_input: Callable) -> baselines.CriticView:
    """What the critic and actor see of one batch: the algorithm's own view
    (the baselines'), or the window as sampled with the actor's inputs at
    its first step and at every next observation."""
    if spec.view is not None:
        return spec.view(batch, history, policy_input)
    return baselines.CriticView(
        critic=batch,
        actor_input=policy_input(batch.obs[:, 0], _extras_at(batch.extras, 0, nxt=False)),
        next_actor_input=policy_input(batch.next_obs, _extras_at(batch.extras, None, nxt=True)))


class UpdateSpec(NamedTuple):
    """The static parts of one update: the networks (flax modules), Adam's
    transform, the targets' :class:`TargetSpec` and the switches and
    constants of the config."""

    actor: Any
    critic: Any
    adam: Any
    targets: TargetSpec
    distributional: bool
    dsac_eps: float
    clip_scale: float
    target_policy: bool
    target_policy_tau: Optional[float]  # None: the traced tau


def critic_update(spec: UpdateSpec, state: LearnerState, batch: Batch, prep: PreparedBatch,
                  values: TargetValues, key: jax.Array) -> tuple[LearnerState, dict]:
    """Steps 3-4: the targets (:func:`critic_targets`, ``key`` for DSAC-T's
    sampled returns), the critic loss and one Adam step; ``step`` advanced.
    ``batch`` is the critic's view of the window."""
    hp = state.hparams
    tgt = critic_targets(spec.targets, prep, batch.terminated, values, hp.gamma, key,
                         spec.distributional)
    valid = prep.valid
    obs0 = _zero_where_not(valid, batch.obs[:, 0])
    act0 = _zero_where_not(valid, batch.action[:, 0])
    loss_fn = lambda cp: critic_loss(  # noqa: E731
        spec.critic, cp, obs0, act0, tgt, prep.weights, valid, state.b, state.omega,
        state.step == 0, hp.tau_b, spec.distributional, spec.dsac_eps, spec.clip_scale)
    params = state.params
    (loss, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params.critic)
    critic_params, critic_opt = adam_step(params.critic, grads, state.critic_opt,
                                          hp.critic_lr, spec.adam)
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


def policy_update(spec: UpdateSpec, state: LearnerState, view: baselines.CriticView,
                  key: jax.Array) -> LearnerState:
    """Step 5: actor (:func:`policy_loss`) and temperature steps on the
    window's first state, then the Polyak updates of the target critic
    (``tau``) and, with ``target_policy``, of the target actor."""
    hp = state.hparams
    params = state.params
    alpha = jnp.exp(params.log_alpha)
    mask0 = view.critic.mask[:, 0]
    obs0 = _zero_where_not(mask0, view.critic.obs[:, 0])
    actor_input = _zero_where_not(mask0, view.actor_input)
    (a_loss, log_prob), a_grads = jax.value_and_grad(
        lambda ap: policy_loss(spec.actor, spec.critic, ap, params.critic, actor_input, obs0,
                               mask0, alpha, key), has_aux=True)(params.actor)
    actor_params, actor_opt = adam_step(params.actor, a_grads, state.actor_opt,
                                        hp.actor_lr, spec.adam)
    al_loss, al_grad = jax.value_and_grad(lambda la: losses.masked_mean(
        losses.temperature_loss(la, log_prob, hp.target_entropy), mask0))(params.log_alpha)
    log_alpha, alpha_opt = adam_step(params.log_alpha, al_grad, state.alpha_opt,
                                     hp.alpha_lr, spec.adam)
    target_critic = optax.incremental_update(params.critic, state.target_critic, hp.tau)
    target_actor = state.target_actor
    if spec.target_policy:
        tau_pi = hp.tau if spec.target_policy_tau is None else spec.target_policy_tau
        target_actor = optax.incremental_update(actor_params, target_actor, tau_pi)
    last = PolicyMetrics(a_loss, al_loss, -losses.masked_mean(log_prob, mask0))
    return state._replace(params=Params(actor_params, params.critic, log_alpha),
                          target_critic=target_critic, actor_opt=actor_opt,
                          alpha_opt=alpha_opt, last_policy=last, target_actor=target_actor)


def make_learner(config: LearnerConfig, obs_size: int, action_size: int,
                 delay: delays_lib.DelayLike = None, *,
                 policy_input: Optional[Callable] = None,
                 policy_input_size: Optional[int] = None,
                 replay_fields: Sequence[str] = ()) -> Learner:
    """Builds the learner for ``config.algo`` from the parts above.

    Args:
      config: :class:`LearnerConfig`.
      obs_size: observation size ``O`` (the critic's state input).
      action_size: action size ``A``; actions are in ``[-1, 1]``.
      delay: the TOTAL delay distribution (observation delay convolved with
        action delay), anything :func:`dadac_jax.core.delays.resolve` accepts.
        Ignored (one-hot at 0) for sac and dsac, which still record it.
        With ``config.delay_model == "estimated"`` it is not used by the
        target: the window is ``config.max_delay + 1`` and the PMF is
        ``state.pmf``, uniform after ``init``.
      policy_input: hook ``(obs, info) -> actor input`` for baselines
        (default :func:`default_policy_input`).
      policy_input_size: the actor input size (default ``obs_size``).
      replay_fields: info fields the replay must store for this learner.
    """
    if not isinstance(config, LearnerConfig):
        raise TypeError(f"config must be a LearnerConfig, got {type(config).__name__}")
    obs_size = check_int("obs_size", obs_size)
    action_size = check_int("action_size", action_size)
    delay = delays_lib.resolve(delay)
    spec = config.algorithm
    algo = config.algo
    history = config.action_history(delay)
    if spec.augmented:  # the obs and the last actions sent; the fields for the critic's view
        default_input, default_size = baselines.augment, obs_size + history * action_size
    else:
        default_input, default_size = default_policy_input, obs_size
    replay_fields = tuple(replay_fields) + spec.replay_fields(history)
    policy_input_size = default_size if policy_input_size is None else check_int(
        "policy_input_size", policy_input_size)
    policy_input = default_input if policy_input is None else policy_input
    replay_fields = tuple(dict.fromkeys(replay_fields))
    for f in replay_fields:
        if not isinstance(f, str) or f not in env_info.BY_NAME:
            raise ValueError(f"replay_fields: {f!r} is not a delayed-env info field; valid: "
                             f"{', '.join(env_info.BY_NAME)}")

    estimated = config.estimated_delay
    if estimated:  # traced: the spec's constant is only its shape (every offset on the support)
        pmf_np = np.full((config.max_delay + 1,), 1.0 / (config.max_delay + 1), np.float32)
    elif config.value_correction:
        pmf_np = np.asarray(delay.pmf, np.float32)
    else:
        pmf_np = np.ones((1,), np.float32)
    tspec = make_target_spec(pmf_np, config.discount_mode, config.offset_samples,
                             config.segment_length)
    segment_length = tspec.segment_length
    # The replay window; the targets run on the critic's view of it, whose
    # window is the PMF's length (the baselines view one step of a longer window).
    window = spec.window(tspec.window, history)
    distributional = config.distributional
    policy_delay = config.policy_delay

    actor = TanhGaussianActor(action_size, config.hidden_sizes, config.activation,
                              log_std_min=float(config.log_std_min),
                              log_std_max=float(config.log_std_max),
                              matmul_dtype=config.matmul_dtype)
    target_policy = bool(config.target_policy)
    tau_pi = config.target_policy_tau  # None: the traced tau
    critic = TwinCritic(config.hidden_sizes, config.activation, distributional, config.min_std,
                        matmul_dtype=config.matmul_dtype)
    adam = optax.scale_by_adam(eps=config.adam_eps)
    uspec = UpdateSpec(actor, critic, adam, tspec, distributional, config.dsac_eps,
                       config.clip_scale, target_policy, tau_pi)

    def init(key: jax.Array, hparams: Optional[Hyperparams] = None) -> LearnerState:
        k_actor, k_critic = jax.random.split(key)
        actor_params = actor.init(k_actor, jnp.zeros((policy_input_size,), jnp.float32))
        critic_params = critic.init(k_critic, jnp.zeros((obs_size,), jnp.float32),
                                    jnp.zeros((action_size,), jnp.float32))
        log_alpha = jnp.asarray(math.log(config.init_alpha), jnp.float32)
        hp = config.hyperparams(action_size) if hparams is None else Hyperparams(
            *(jnp.asarray(v, jnp.float32) for v in hparams))
        return LearnerState(
            params=Params(actor_params, critic_params, log_alpha),
            target_critic=jax.tree.map(jnp.copy, critic_params),  # own buffers (donation)
            actor_opt=adam.init(actor_params),
            critic_opt=adam.init(critic_params),
            alpha_opt=adam.init(log_alpha),
            b=jnp.zeros((2,), jnp.float32),
            omega=jnp.zeros((2,), jnp.float32),
            step=jnp.zeros((), jnp.int32),
            hparams=hp,
            last_policy=PolicyMetrics(*(jnp.zeros((), jnp.float32) for _ in range(3))),
            target_actor=jax.tree.map(jnp.copy, actor_params) if target_policy else None,
            pmf=jnp.asarray(pmf_np) if estimated else None,
        )

    span = window + segment_length - 1  # transitions per sample (per segment)

    def _check_batch(batch: Batch) -> Batch:
        if batch.reward.ndim != 2:
            raise ValueError(f"batch.reward must be [B, W], got shape {batch.reward.shape}")
        w = batch.reward.shape[1]
        if w < span:
            what = (f"the learner's window {window}" if segment_length == 1 else
                    f"the {span} transitions of a segment of {segment_length} windows of {window}")
            raise ValueError(f"batch window {w} is shorter than {what} "
                             f"({algo} with delay {delay.name!r}); sample longer windows")
        if batch.obs.shape[-1] != obs_size or batch.action.shape[-1] != action_size:
            raise ValueError(f"batch obs/action sizes {batch.obs.shape[-1]}/"
                             f"{batch.action.shape[-1]} do not match the learner's "
                             f"{obs_size}/{action_size}")
        if w == span:
            return batch
        return jax.tree.map(lambda x: x[:, :span], batch)

    def view(batch: Batch) -> baselines.CriticView:
        return critic_view(spec, batch, history, policy_input)

    def windows(batch: Batch) -> Batch:
        """The windows a sample holds: itself, or a segment's ``L``."""
        return batch if segment_length == 1 else replay_lib.segment_windows(batch, window)

    def _target_values(state: LearnerState, prep: PreparedBatch) -> TargetValues:
        next_actor = state.target_actor if target_policy else state.params.actor
        return target_values(actor, critic, next_actor, state.target_critic,
                             state.params.log_alpha, prep.next_input, prep.next_obs, prep.noise)

    def critic_step(state: LearnerState, batch: Batch, key: jax.Array):
        """Steps 1-4: one critic update (and the running b, omega); advances ``step``."""
        v = view(_check_batch(batch))
        k_next, k_z = jax.random.split(key)
        prep = prepare_batch(tspec, v, k_next, action_size, state.pmf)
        return critic_update(uspec, state, windows(v.critic), prep, _target_values(state, prep),
                             k_z)

    def policy_step(state: LearnerState, batch: Batch, key: jax.Array):
        """Step 5: actor and temperature updates on obs_t, Polyak target update
        (of the target critic, and of the target actor when ``target_policy``)."""
        return policy_update(uspec, state, view(windows(_check_batch(batch))), key)

    def _finish(state: LearnerState, metrics: dict):
        metrics = dict(metrics,
                       actor_loss=state.last_policy.actor_loss,
                       alpha_loss=state.last_policy.alpha_loss,
                       entropy=state.last_policy.entropy,
                       alpha=jnp.exp(state.params.log_alpha))
        return state, metrics

    def update(state: LearnerState, batch: Batch, key: jax.Array, do_policy=None):
        k_critic, k_policy = jax.random.split(key)
        batch = _check_batch(batch)
        if do_policy is None:
            do_policy = state.step % policy_delay == policy_delay - 1
        state, metrics = critic_step(state, batch, k_critic)
        state = jax.lax.cond(do_policy, policy_step, lambda s, b, k: s, state, batch, k_policy)
        return _finish(state, metrics)

    def update_cycle(state: LearnerState, batches: Batch, key: jax.Array):
        """``policy_delay`` updates in one call: the same maths as
        ``update(state, batches[i], keys[i])`` for ``i < policy_delay`` with
        ``keys = jax.random.split(key, policy_delay)``, when ``state.step``
        is a multiple of ``policy_delay``.

        Within a cycle the actor, temperature and target critic do not change
        until its last update, so the target networks run once on the
        next observations of all its batches (``policy_delay`` times larger
        matmuls); the critic updates then run in order. ``batches`` has a
        leading ``[policy_delay]`` axis; metrics come back stacked ``[policy_delay]``
        (as from ``lax.scan`` over ``update``).
        """
        lead = jax.tree.leaves(batches)[0].shape[0]
        if lead != policy_delay:
            raise ValueError(f"update_cycle takes {policy_delay} stacked batches "
                             f"(policy_delay), got {lead}")
        subs = [view(_check_batch(jax.tree.map(lambda x: x[i], batches))) for i in range(lead)]
        keys = jax.random.split(key, lead)
        k_critic, k_policy = zip(*(jax.random.split(k) for k in keys))
        k_next, k_z = zip(*(jax.random.split(k) for k in k_critic))
        preps = [prepare_batch(tspec, b, k, action_size, state.pmf) for b, k in zip(subs, k_next)]
        values = _target_values(state, jax.tree.map(lambda *x: jnp.stack(x), *preps))
        out = []
        for i in range(lead):
            values_i = jax.tree.map(lambda x: x[i], values)
            state, metrics = critic_update(uspec, state, windows(subs[i].critic), preps[i],
                                           values_i, k_z[i])
            if i == lead - 1:
                state = policy_step(state, jax.tree.map(lambda x: x[i], batches), k_policy[i])
            state, metrics = _finish(state, metrics)
            out.append(metrics)
        return state, jax.tree.map(lambda *m: jnp.stack(m), *out)

    def act(params: Params, obs: jax.Array, key: jax.Array, deterministic=False) -> jax.Array:
        mean, log_std = actor.apply(params.actor, obs)
        greedy = deterministic_action(mean)
        if isinstance(deterministic, bool) and deterministic:
            return greedy
        sampled, _ = action_from_noise(mean, log_std, jax.random.normal(key, mean.shape))
        if isinstance(deterministic, bool):
            return sampled
        return jnp.where(deterministic, greedy, sampled)

    def acting_params(state: LearnerState) -> Params:
        return state.params

    return Learner(init=init, update=update, act=act, acting_params=acting_params,
                   update_cycle=update_cycle, critic_step=critic_step,
                   policy_step=policy_step, config=config, window=window,
                   pmf=pmf_np, delay=delay, obs_size=obs_size, action_size=action_size,
                   policy_input_size=policy_input_size, replay_fields=replay_fields,
                   action_history=history,
                   policy_input=policy_input, actor=actor, critic=critic)
