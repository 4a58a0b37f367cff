"""The packet queues of the delay transform (:mod:`dadac_envs.delay`): two
ring buffers, one per stream, and the maths of sending and delivering.

Every packet arrives within ``max_delay`` steps, so each stream is a ring
buffer of ``max_delay + 1`` slots indexed by creation step modulo the size;
"newest arrived" is a masked argmax over it. All per-step work is O(max_delay)
work on small arrays (no Python loops over time): payload rows (observations,
actions) are written with an in-place dynamic update and read with one
dynamic index (a batched scatter/gather under ``vmap``, not one-hot selects
over the whole buffer); the small per-slot metadata (send step, arrival step,
reward, flags) uses one-hot selects. On an episode reset every slot is marked
empty (``sent = -1``); payload rows of empty slots are never read and are
overwritten before they can be, so they are not cleared
(:data:`PAYLOAD_FIELDS`).

The agent's reward is the cumulative reward of the packet it now holds minus
that of the packet it held before. Instead of the cumulative sum, each packet
stores its own step's env reward, and the agent's reward is the sum over the
packets created after the old held one up to the new one: the same number
(all those packets are still in the ring buffer) without the float32
cancellation error of subtracting two large cumulative sums.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dadac_jax.core import delays as delays_lib

__all__ = ["DelayQueues", "PAYLOAD_FIELDS", "ActionStream", "ObsStream", "Held", "where_tree",
           "draw_delay", "next_link", "first_link", "first_links", "next_links", "draw_losses",
           "expired_lost", "LOST", "inverse_cdf_table", "newest_arrived", "arrivals", "empty_queues", "send_action",
           "send_observation", "deliver"]

#: Queue fields holding packet contents. On an episode reset they are not
#: cleared: the slots are marked empty and their rows can never be read.
PAYLOAD_FIELDS = ("act_buf", "obs_buf", "obs_reward", "obs_term", "obs_trunc")

_F32 = jnp.float32
_I32 = jnp.int32
#: The arrival step of a lost packet: never reached, so it never arrives.
LOST = int(np.iinfo(np.int32).max)
#: ``fold_in`` data of the link states' and of the losses' uniforms (apart
#: from the delays', so a run without them draws the same delays).
LINK_STREAM, LOSS_STREAM = 0x11A6, 0x1055


@struct.dataclass
class DelayQueues:
    """Internal state of the delay transform (one env, unbatched)."""

    key: jax.Array            # uint32[2], advances every step and across episodes
    t: jax.Array              # int32, agent steps taken in this episode
    # action stream: ring buffer indexed by send step % (K_a + 1)
    act_buf: jax.Array        # f32 [K_a+1, A]
    act_sent: jax.Array       # i32 [K_a+1], -1 = empty
    act_arrive: jax.Array     # i32 [K_a+1]
    applied: jax.Array        # f32 [A], the action the simulator applies
    applied_sent: jax.Array   # i32, its send step (-1 = the zero action)
    # observation stream: ring buffer indexed by creation step % (K_o + 1)
    obs_buf: jax.Array        # f32 [K_o+1, O]
    obs_sent: jax.Array       # i32 [K_o+1], creation step, -1 = empty
    obs_arrive: jax.Array     # i32 [K_o+1]
    obs_reward: jax.Array     # f32 [K_o+1], env reward of the creating step (0 for copies)
    obs_term: jax.Array       # bool [K_o+1]
    obs_trunc: jax.Array      # bool [K_o+1]
    held_obs: jax.Array       # f32 [O], the agent's observation
    held_sent: jax.Array      # i32, its creation step (-1 = initial obs)
    held_term: jax.Array      # bool
    held_trunc: jax.Array     # bool
    history: Optional[jax.Array]  # f32 [H, A] or None
    sim: Any                  # inner sim State without pipeline_state (dict)
    sim_init: Any             # cached initial inner sim State ("cached") or None
    # only with an observation-delay switch (None otherwise):
    clock: Optional[jax.Array] = None          # i32, steps since the explicit reset
    obs_switch_at: Optional[jax.Array] = None  # i32, clock from which the second P_o holds
    # only with packet ages (None otherwise): the send step of the action that
    # produced an observation (the one applied in the physics step that made it)
    sim_act_sent: Optional[jax.Array] = None   # i32, of the simulator's current obs (-1 at reset)
    obs_act_sent: Optional[jax.Array] = None   # i32 [K_o+1], of each packet
    held_act_sent: Optional[jax.Array] = None  # i32, of the held packet
    # only for a Markov channel (None otherwise): its link state, the one the
    # next packet is sent in; it runs on across episodes
    act_link: Optional[jax.Array] = None       # i32, the action channel's
    obs_link: Optional[jax.Array] = None       # i32, the observation channel's
    # only with observation loss (None otherwise): the env rewards of lost
    # packets created after the held one whose slots were reused since; the
    # next delivery adds them to the agent's reward
    obs_carry: Optional[jax.Array] = None      # f32
    # only with sensor groups (None otherwise): each group's ring and held
    # packet (:mod:`dadac_envs.sensor_queues`)
    sensors: Optional[tuple] = None


class ActionStream(NamedTuple):
    """The action stream's fields of :class:`DelayQueues` after a send."""

    act_buf: jax.Array
    act_sent: jax.Array
    act_arrive: jax.Array
    applied: jax.Array
    applied_sent: jax.Array


class ObsStream(NamedTuple):
    """The observation ring's fields of :class:`DelayQueues` after a send."""

    obs_buf: jax.Array
    obs_sent: jax.Array
    obs_arrive: jax.Array
    obs_reward: jax.Array
    obs_term: jax.Array
    obs_trunc: jax.Array
    obs_act_sent: Optional[jax.Array] = None
    obs_carry: Optional[jax.Array] = None


class Held(NamedTuple):
    """The agent's held packet (:class:`DelayQueues` ``held_*`` fields)."""

    held_obs: jax.Array
    held_sent: jax.Array
    held_term: jax.Array
    held_trunc: jax.Array
    held_act_sent: Optional[jax.Array] = None


def where_tree(c, x, y):
    """``jnp.where`` over matching pytrees with a scalar condition."""
    return jax.tree.map(lambda a, b: jnp.where(c, a, b), x, y)


def inverse_cdf_table(rows) -> np.ndarray:
    """float32 ``[R, N - 1]``: per row of ``rows`` (``[R, N]``, each summing to
    1), the cumulative sums an inverse-CDF draw compares a uniform with; an
    entry past which the row has no mass is 2 (never reached), so a draw
    never lands on a zero-probability index through float32 rounding."""
    p = np.asarray(rows, np.float64)
    cdf = np.cumsum(p, axis=-1)[..., :-1]
    rest = np.cumsum(p[..., ::-1], axis=-1)[..., ::-1][..., 1:]  # mass above each index
    return np.where(rest > 0, cdf, 2.0).astype(np.float32)


def draw_delay(dist: delays_lib.DelayDistribution, u: jax.Array, link=None) -> jax.Array:
    """Inverse-CDF draw from one uniform ``u`` in [0, 1): P(d = k) = pmf[k];
    for a :class:`~dadac_jax.core.delays.MarkovDelay`, from the PMF of link
    state ``link``: P(d = k) = pmfs[link, k]."""
    if dist.is_deterministic:
        return jnp.int32(dist.max_delay)
    if link is not None:
        cdf = jnp.asarray(inverse_cdf_table(dist.pmfs))[link]
    else:
        cdf = jnp.asarray(inverse_cdf_table(dist.pmf))
    return jnp.sum(u >= cdf).astype(_I32)


def next_link(dist: delays_lib.MarkovDelay, link, u: jax.Array) -> jax.Array:
    """The link state after ``link``, from one uniform ``u`` in [0, 1):
    P(next = j) = transition[link, j]."""
    return jnp.sum(u >= jnp.asarray(inverse_cdf_table(dist.transition))[link]).astype(_I32)


def first_link(dist: delays_lib.MarkovDelay, u: jax.Array) -> jax.Array:
    """A link state drawn from the stationary distribution, from one uniform."""
    return jnp.sum(u >= jnp.asarray(inverse_cdf_table(dist.stationary))).astype(_I32)


def _markov(channels) -> bool:
    return any(isinstance(d, delays_lib.MarkovDelay) for d in channels)


def first_links(channels, key) -> tuple:
    """The link states of the Markov channels among ``channels`` (action,
    observation) at an explicit reset, drawn from their stationary
    distributions with uniforms of their own stream of ``key``; None for a
    channel that is not one."""
    if not _markov(channels):
        return None, None
    u = jax.random.uniform(jax.random.fold_in(key, LINK_STREAM), (2,), _F32)
    return tuple(first_link(d, u[i]) if isinstance(d, delays_lib.MarkovDelay) else None
                 for i, d in enumerate(channels))


def next_links(channels, links, key) -> tuple:
    """The Markov channels' link states after ``links`` (one uniform each,
    of their own stream of the step's draw key ``key``)."""
    if not _markov(channels):
        return tuple(links)
    u = jax.random.uniform(jax.random.fold_in(key, LINK_STREAM), (2,), _F32)
    return tuple(None if s is None else next_link(d, s, u[i])
                 for i, (d, s) in enumerate(zip(channels, links)))


def draw_losses(probabilities, key) -> tuple:
    """Whether this step's packets (action, observation) are lost, given the
    streams' loss ``probabilities``: one uniform each of their own stream of
    the step's draw key ``key``; None for a stream without loss."""
    if not any(probabilities):
        return None, None
    u = jax.random.uniform(jax.random.fold_in(key, LOSS_STREAM), (2,), _F32)
    return tuple(None if p == 0 else u[i] < p for i, p in enumerate(probabilities))


def arrivals(sent, arrive, t):
    """Per delay ``d`` (index), how many packets of a ring buffer arrive at
    step ``t`` with delay ``d``: a one-hot compare-and-sum over the slots
    (each slot's delay is its arrival minus its send step, at most the ring
    size minus one; empty slots, ``sent = -1``, never count)."""
    n = sent.shape[0]
    delay = jnp.where((sent >= 0) & (arrive == t), arrive - sent, jnp.int32(-1))
    return jnp.sum(delay[:, None] == jnp.arange(n, dtype=_I32)[None, :], axis=0, dtype=_I32)


def newest_arrived(sent, arrive, t, held_sent):
    """Masked argmax over a ring buffer: the newest packet that has arrived by
    ``t`` and is newer than the held one (older late arrivals are dropped).
    Returns (its slot, found?, its send step or ``held_sent``)."""
    ok = (arrive <= t) & (sent > held_sent)
    score = jnp.where(ok, sent, jnp.int32(-2))
    slot = jnp.argmax(score).astype(_I32)
    best = score[slot]
    found = best > held_sent
    return slot, found, jnp.where(found, best, held_sent)


def empty_queues(sim, key, sim_init, *, action_slots: int, obs_slots: int, action_size: int,
                 history: int, switch_at: Optional[int],
                 packet_ages: bool = False, links=(None, None),
                 obs_loss: bool = False) -> DelayQueues:
    """Queues of a new episode whose simulator state is ``sim``: both rings
    empty, the zero action applied, the simulator's observation held.

    ``action_slots``, ``obs_slots``: the ring sizes (``K_a + 1``, ``K_o + 1``);
    ``history``: H, the actions kept (0: none); ``switch_at``: the switch step
    of an observation-delay switch (None without one: no clock);
    ``packet_ages``: keep each packet's producing action (the initial
    observation's is the zero action, sent at step -1); ``links``: the link
    states ``(action, observation)`` of Markov channels (None for another);
    ``obs_loss``: observation packets can be lost (keep the lost ones' rewards)."""
    ka, ko = action_slots, obs_slots
    obs = jnp.asarray(sim.obs, _F32)
    a = action_size
    empty = lambda n: jnp.full((n,), -1, _I32)  # noqa: E731
    return DelayQueues(
        key=key,
        t=jnp.zeros((), _I32),
        act_buf=jnp.zeros((ka, a), _F32),
        act_sent=empty(ka),
        act_arrive=jnp.zeros((ka,), _I32),
        applied=jnp.zeros((a,), _F32),
        applied_sent=jnp.full((), -1, _I32),
        obs_buf=jnp.zeros((ko,) + obs.shape, _F32),
        obs_sent=empty(ko),
        obs_arrive=jnp.zeros((ko,), _I32),
        obs_reward=jnp.zeros((ko,), _F32),
        obs_term=jnp.zeros((ko,), bool),
        obs_trunc=jnp.zeros((ko,), bool),
        held_obs=obs,
        held_sent=jnp.full((), -1, _I32),
        held_term=jnp.zeros((), bool),
        held_trunc=jnp.zeros((), bool),
        history=jnp.zeros((history, a), _F32) if history else None,
        sim=dict(obs=sim.obs, reward=sim.reward, done=sim.done, metrics=sim.metrics,
                 info=sim.info),
        sim_init=sim_init,
        clock=None if switch_at is None else jnp.zeros((), _I32),
        obs_switch_at=None if switch_at is None else jnp.asarray(switch_at, _I32),
        sim_act_sent=jnp.full((), -1, _I32) if packet_ages else None,
        obs_act_sent=empty(ko) if packet_ages else None,
        held_act_sent=jnp.full((), -1, _I32) if packet_ages else None,
        act_link=links[0],
        obs_link=links[1],
        obs_carry=jnp.zeros((), _F32) if obs_loss else None,
    )


def send_action(q: DelayQueues, t, a, d_a, slots: int, lost=None) -> ActionStream:
    """The action packet ``a`` sent at step ``t`` with delay ``d_a`` enters
    the action ring (``slots`` = K_a + 1), never to arrive when ``lost``;
    the newest arrived action is the one applied (the applied one stays when
    none newer arrived)."""
    slot_a = jnp.arange(slots, dtype=_I32) == t % slots  # small metadata: one-hot writes
    act_buf = q.act_buf.at[t % slots].set(a)             # payload: in-place row write
    act_sent = jnp.where(slot_a, t, q.act_sent)
    act_arrive = jnp.where(slot_a, _arrival(t, d_a, lost), q.act_arrive)
    i_a, found_a, applied_sent = newest_arrived(act_sent, act_arrive, t, q.applied_sent)
    applied = jnp.where(found_a, act_buf[i_a], q.applied)
    return ActionStream(act_buf, act_sent, act_arrive, applied, applied_sent)


def _arrival(t, d, lost):
    """The arrival step of a packet sent at ``t`` with delay ``d``: :data:`LOST` if ``lost``."""
    return t + d if lost is None else jnp.where(lost, jnp.int32(LOST), t + d)


def expired_lost(sent, arrive, t) -> jax.Array:
    """int32 0 or 1: whether the packet in the slot that step ``t`` reuses
    was lost. A packet arrives within ``max_delay`` steps, so one that has
    not when its slot comes round again (``max_delay + 1`` steps after it
    was sent) never will: that is when a receiver can count it lost."""
    slot = t % sent.shape[0]
    return ((sent[slot] >= 0) & (arrive[slot] == LOST)).astype(_I32)


def send_observation(q: DelayQueues, t, obs, env_reward, term, trunc, d_o,
                     slots: int, act_sent=None, lost=None) -> ObsStream:
    """The observation packet created at step ``t`` (``obs``, the step's env
    reward and flags; with packet ages ``act_sent``, the send step of the
    action that produced ``obs``) enters the observation ring (``slots`` =
    K_o + 1) with delay ``d_o``, never to arrive when ``lost``. With loss,
    the reward of a lost packet newer than the held one whose slot this
    packet takes goes to ``obs_carry`` (it is the only packet that leaves the
    ring undelivered and newer than the held one)."""
    i = t % slots
    slot_o = jnp.arange(slots, dtype=_I32) == i
    carry = q.obs_carry
    if carry is not None:
        carry = carry + jnp.where(q.obs_sent[i] > q.held_sent, q.obs_reward[i], jnp.zeros((), _F32))
    obs_buf = q.obs_buf.at[i].set(obs)
    obs_sent = jnp.where(slot_o, t, q.obs_sent)
    obs_arrive = jnp.where(slot_o, _arrival(t, d_o, lost), q.obs_arrive)
    obs_reward = jnp.where(slot_o, env_reward, q.obs_reward)
    obs_term = jnp.where(slot_o, term, q.obs_term)
    obs_trunc = jnp.where(slot_o, trunc, q.obs_trunc)
    obs_act_sent = None if q.obs_act_sent is None else jnp.where(slot_o, act_sent, q.obs_act_sent)
    return ObsStream(obs_buf, obs_sent, obs_arrive, obs_reward, obs_term, obs_trunc, obs_act_sent,
                     carry)


def deliver(q: DelayQueues, o: ObsStream, t) -> tuple[Held, jax.Array, Optional[jax.Array]]:
    """The agent takes the newest packet of ``o`` arrived by ``t`` (keeping
    the held one when none newer arrived); returns it, the agent's reward
    (the env rewards of the packets created after the old held one up to
    the new one, with loss the carried rewards of lost ones among them) and
    the carry left (0 after a delivery; None without loss)."""
    i_o, found_o, held_sent = newest_arrived(o.obs_sent, o.obs_arrive, t, q.held_sent)
    held_obs = jnp.where(found_o, o.obs_buf[i_o], q.held_obs)
    held_term = jnp.where(found_o, o.obs_term[i_o], q.held_term)
    held_trunc = jnp.where(found_o, o.obs_trunc[i_o], q.held_trunc)
    held_act_sent = (None if q.held_act_sent is None
                     else jnp.where(found_o, o.obs_act_sent[i_o], q.held_act_sent))
    # cum(new) - cum(old) == sum of the rewards of packets created in between.
    between = (o.obs_sent > q.held_sent) & (o.obs_sent <= held_sent)
    reward = jnp.sum(jnp.where(between, o.obs_reward, jnp.zeros((), _F32)))
    carry = o.obs_carry
    if carry is not None:
        reward = reward + jnp.where(found_o, carry, jnp.zeros((), _F32))
        carry = jnp.where(found_o, jnp.zeros((), _F32), carry)
    return Held(held_obs, held_sent, held_term, held_trunc, held_act_sent), reward, carry
