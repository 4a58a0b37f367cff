"""Random observation and action delays as a jittable Brax env transform.

:class:`DelayWrapper` implements docs/design.md section 3. Per agent step ``t``
(``t = 0, 1, ...`` within an episode):

1. The agent's action ``a_t`` becomes a packet with delay ``d_a ~ P_a`` that
   reaches the simulator at step ``t + d_a``.
2. The simulator applies the newest arrived action (largest send step); if no
   newer one arrived it keeps the previous one; before the episode's first
   action arrives it applies zeros.
3. Physics advances one env step (env reward ``rho_t``, termination and
   time-limit flags). Once the simulator has terminated or hit its time limit
   physics is frozen: its state stops changing and ``env_reward`` is 0.
4. The simulator sends an observation packet (observation, cumulative episode
   reward, terminated and truncated flags) with delay ``d_o ~ P_o``; while
   frozen this is a copy of the final packet, each copy with its own delay.
5. The agent holds the newest arrived packet (largest creation step); a packet
   older than the held one is dropped; if nothing newer arrived it keeps the
   held one. The agent's reward is the cumulative reward of the packet it now
   holds minus that of the packet it held before. So the agent's rewards sum
   to the env's rewards over each episode.

   Implementation: instead of the cumulative sum, each packet stores its own
   step's env reward, and the agent's reward is the sum over the packets
   created after the old held one up to the new one. That is the same number
   (all those packets are still in the ring buffer, see below) without the
   float32 cancellation error of subtracting two large cumulative sums.
6. The agent's episode ends (``done = 1``) at the step it receives a packet
   carrying a flag. Only then are the simulator, both queues and all counters
   reset (with ``auto_reset=True``, in the same step, Brax style).

Every packet arrives within ``max_delay`` steps, so each stream is a ring
buffer of ``max_delay + 1`` slots indexed by creation step modulo the size;
"newest arrived" is a masked argmax over it. All per-step work is O(max_delay)
work on small arrays (no Python loops over time): payload rows (observations,
actions) are written with an in-place dynamic update and read with one
dynamic index (a batched scatter/gather under ``vmap``, measured cheaper than
one-hot selects over the whole buffer); the small per-slot metadata (send
step, arrival step, reward, flags) uses one-hot selects. On an episode reset
every slot is marked empty (``sent = -1``); payload rows of empty slots are
never read and are overwritten before they can be, so they are not cleared.

Delays are drawn per env and per packet from the key in the state (inverse
CDF of one uniform per packet; the key is split every step): identical keys
give identical runs, vmapped envs with different keys draw independently.

Conventions (``t`` = index of the step being taken, the reset state is "step
-1"): the initial observation counts as created at step -1 and delivered at
once; the zero action counts as sent at step -1. Hence ``obs_age`` is
``t - creation step`` of the held packet (0 at reset and with no delay; ``k``
once ``t >= k - 1`` under a fixed delay ``k``) and ``action_age`` is
``t - send step`` of the applied action.

``state.info`` keys (all present at reset and after every step, fixed dtypes):

  ``obs_age``      int32    steps since the held observation was created
  ``action_age``   int32    steps since the applied action was sent
  ``true_obs``     float32  [obs_size] observation of the current simulator state
  ``env_reward``   float32  the simulator's reward this step (0 while frozen)
  ``env_terminated``, ``env_truncated`` float32  the simulator's own flags after
                   this step (undelayed; they stay 1 while it is frozen)
  ``env_stepped``  float32  1 when physics advanced this step, 0 while frozen
                   (and at reset): the undelayed transition is a real one
  ``terminated``   float32  flag in the delivered packet (agent side)
  ``truncated``    float32  time-limit flag in the delivered packet (agent side)
  ``next_obs``     float32  delivered observation before any auto-reset
  ``next_true_obs`` float32 simulator observation before any auto-reset
  ``action_history`` float32 [H, action_size] last H actions sent, oldest
                   first (after step t it ends with a_t), only when H > 0
  ``next_action_history`` the same before any auto-reset, only when H > 0
  ``obs_delay_sample``, ``action_delay_sample`` int32, the delays drawn for
                   this step's two packets, only with ``record_delays=True``
  ``obs_arrivals`` int32    [K_o + 1] entry ``d``: how many observation packets
                   reached the agent this step (arrival step ``t``) with delay
                   ``d`` (arrival minus creation step); zeros at reset
  ``action_arrivals`` int32 [K_a + 1] the same for the action packets that
                   reached the simulator this step

``K_o`` and ``K_a`` are the largest delays of the two ring buffers (their
sizes minus one; ``K_o`` covers both observation distributions when the
delay switches, see below). The arrival counts are what a real agent can
measure of the delays: each arriving packet carries its send stamp. Every
packet that arrives counts, also one that is dropped because it is older than
the packet already held (or than the action already applied); the initial
observation (created at step -1, delivered at once) is not a delayed packet
and never counts. On a real system the agent reads the observation arrivals
when they happen, but learns the action arrivals only one observation later,
from the simulator's packets, which carry the send stamps of the actions it
applied; here both are reported in the step they happen. The counts are taken
from the step's ring buffers before any auto-reset, and packets still in
flight when an episode ends are discarded with the queues and never counted:
the arrivals are censored at each episode end, which slightly favours short
delays (a long-delayed packet is more likely to be still in flight). Over a
run with no episode end, the counts of each delay add up exactly to the
number of packets drawn with that delay that have arrived.

With auto-reset, ``obs``, ``obs_age``, ``action_age``, ``true_obs`` and
``action_history`` describe the state after the reset (the new episode's
first observation, ages 0, zero history); ``reward``, ``done``,
``env_reward``, the ``env_*`` flags, ``terminated``, ``truncated`` and the ``next_*`` keys describe
the transition that just ended. When ``done`` is 0 the ``next_*`` keys equal
their current counterparts.

Drift (``obs_delay_switch=(S, delay)``): the observation delay of the packet
created at a step whose ``clock`` is ``>= S`` is drawn from the second
distribution, earlier packets from the first (``obs_delay``), with the same
single uniform and inverse CDF. The clock counts this env's steps since its
explicit :meth:`DelayWrapper.reset` (0 during the first step) and keeps
counting across auto-resets; it and the switch step ``S`` are traced data in
the queues (``clock``, ``obs_switch_at``: ``S`` is set by ``reset`` and
carried unchanged), so the switch firing compiles nothing, and one compiled
step serves any ``S`` written into the state. The observation ring has
``max(K_1, K_2) + 1`` slots. Packets still in flight at the switch keep their
old delays. Without a switch both fields are None and everything is as
before, bitwise. ``obs_delay`` and ``total_delay`` are the distributions
before the switch; :meth:`DelayWrapper.obs_delay_at` and
:meth:`DelayWrapper.total_delay_at` give those in force at an env step.
(The int32 clock wraps after 2**31 steps of one env.)

Simulator resets on auto-reset (``sim_reset``): ``"fresh"`` calls the inner
env's ``reset`` with a new key (every step, selected under ``where``, which is
cheap for pure-JAX envs like pendulum); ``"cached"`` restores the simulator
state produced by the last explicit :meth:`DelayWrapper.reset` (Brax's
``AutoResetWrapper`` approach: no reset computation per step, but every
episode of an env starts from the same initial state). Queues, counters, held
observation, cumulative reward and action history are always reset; the PRNG
key keeps advancing, so delay draws are never reused.
"""

from __future__ import annotations

from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from flax import struct
from jax import lax

from dadac_jax.core import delays as delays_lib
from dadac_jax.core import env_info
from dadac_jax.core.validation import check_int

__all__ = ["DelayWrapper", "DelayState", "DelayQueues", "canonicalize", "SIM_RESET_MODES",
           "PAYLOAD_FIELDS", "resolve_switch"]

SIM_RESET_MODES = ("fresh", "cached")

#: Queue fields holding packet contents. On an episode reset they are not
#: cleared: the slots are marked empty and their rows can never be read.
PAYLOAD_FIELDS = ("act_buf", "obs_buf", "obs_reward", "obs_term", "obs_trunc")

_F32 = jnp.float32
_I32 = jnp.int32


def _canonical_leaf(x):
    x = jnp.asarray(x)
    dt = x.dtype
    if jnp.issubdtype(dt, jnp.floating):
        target = _F32
    elif jnp.issubdtype(dt, jnp.bool_):
        target = jnp.bool_
    elif jnp.issubdtype(dt, jnp.unsignedinteger):
        target = jnp.uint32
    elif jnp.issubdtype(dt, jnp.integer):
        target = _I32
    else:  # PRNG key arrays and anything exotic: leave as is
        return x
    # convert_element_type also drops weak types, so reset and step agree.
    return lax.convert_element_type(x, target)


def canonicalize(tree):
    """Casts every leaf to a fixed dtype (float32/int32/uint32/bool), not weak.

    Brax envs return e.g. a strong float32 ``done`` from ``reset`` and a weak
    one from ``step``; a jitted step fed its own output would then compile
    twice. Casting both to the same types makes the pytrees identical.
    Also rebuilds every container, so in-place ``dict`` updates made by
    wrapped envs (``state.info[...] = ...``) cannot reach the caller's copy.
    """
    return jax.tree.map(_canonical_leaf, tree)


#: ``info`` keys describing the step just taken (not the state after it): a
#: transition reads these, and every ``next_*`` key, from the state *after*
#: the step, and the other keys from the state it acted in.
#: The ``info`` keys that describe the step just taken (:mod:`dadac_jax.core.env_info`).
STEP_INFO_KEYS = env_info.STEP_FIELDS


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


@struct.dataclass
class DelayState(State):
    """A Brax ``State`` whose ``delay`` field holds the transform's queues.

    ``pipeline_state`` is the simulator's physics state (not delayed), ``obs``
    the delivered observation, ``reward`` the agent's reward, ``done`` the end
    of the agent's episode (float32), ``metrics`` the simulator's metrics.
    """

    delay: Optional[DelayQueues] = None


def _where(c, x, y):
    """``jnp.where`` over matching pytrees with a scalar condition."""
    return jax.tree.map(lambda a, b: jnp.where(c, a, b), x, y)


def _arrivals(sent, arrive, t):
    """Per delay ``d`` (index), how many packets of a ring buffer arrive at
    step ``t`` with delay ``d``: a one-hot compare-and-sum over the slots
    (each slot's delay is its arrival minus its send step, at most the ring
    size minus one; empty slots, ``sent = -1``, never count)."""
    n = sent.shape[0]
    delay = jnp.where((sent >= 0) & (arrive == t), arrive - sent, jnp.int32(-1))
    return jnp.sum(delay[:, None] == jnp.arange(n, dtype=_I32)[None, :], axis=0, dtype=_I32)


def resolve_switch(spec):
    """Validates an ``obs_delay_switch``: None, or a pair ``(step, delay)``
    with ``step`` an integer >= 0 and ``delay`` anything
    :func:`dadac_jax.core.delays.resolve` accepts. Returns None or
    ``(int step, DelayDistribution)``; a ValueError naming the bad value
    otherwise."""
    if spec is None:
        return None
    if not isinstance(spec, (tuple, list)) or len(spec) != 2:
        raise ValueError(f"obs_delay_switch must be None or a pair (step, delay), got {spec!r}")
    step, delay = spec
    step = check_int("obs_delay_switch step", step, minimum=0)
    if step > np.iinfo(np.int32).max:
        raise ValueError(f"obs_delay_switch step must fit in int32, got {step!r}")
    try:
        dist = delays_lib.resolve(delay)
    except (TypeError, ValueError) as e:
        raise ValueError(f"obs_delay_switch delay {delay!r} is not a delay: {e}") from e
    return step, dist


def _newest_arrived(sent, arrive, t, held_sent):
    """Masked argmax over a ring buffer: the newest packet that has arrived by
    ``t`` and is newer than the held one (older late arrivals are dropped).
    Returns (its slot, found?, its send step or ``held_sent``)."""
    ok = (arrive <= t) & (sent > held_sent)
    score = jnp.where(ok, sent, jnp.int32(-2))
    slot = jnp.argmax(score).astype(_I32)
    best = score[slot]
    found = best > held_sent
    return slot, found, jnp.where(found, best, held_sent)


class DelayWrapper(Env):
    """Delays the observations and/or actions of a (time-limited) Brax env.

    Args:
      env: the simulator, an unbatched Brax ``Env`` whose ``done`` is its
        termination or time limit and whose ``info['truncation']`` (if present,
        as with Brax's ``EpisodeWrapper``) marks the time limit.
      obs_delay, action_delay: anything :func:`dadac_jax.core.delays.resolve`
        accepts (None = no delay, a name, a PMF vector, a distribution).
      action_history: H >= 0; with H > 0 ``info['action_history']`` holds the
        last H actions sent.
      auto_reset: reset (Brax style) in the step where the agent's episode ends.
      sim_reset: ``"fresh"`` or ``"cached"`` (see the module docstring).
      record_delays: also put the delays drawn each step into ``info``.
      obs_delay_switch: None, or ``(step, delay)``: observation packets
        created from this env's ``step``-th step since its explicit reset on
        (counted across auto-resets) draw their delay from ``delay`` instead
        of ``obs_delay`` (the module docstring, "Drift").

    ``reset(rng)`` takes a raw ``uint32[2]`` key (a typed key is converted);
    ``reset``/``step`` are unbatched: ``jax.vmap`` them for many envs.
    """

    def __init__(self, env: Env, obs_delay=None, action_delay=None, *,
                 action_history: int = 0, auto_reset: bool = True,
                 sim_reset: str = "fresh", record_delays: bool = False,
                 obs_delay_switch=None):
        action_history = check_int("action_history", action_history, minimum=0)
        if sim_reset not in SIM_RESET_MODES:
            raise ValueError(f"sim_reset must be one of {SIM_RESET_MODES}, got {sim_reset!r}")
        self.env = env
        self._obs_delay = delays_lib.resolve(obs_delay)
        self._action_delay = delays_lib.resolve(action_delay)
        self._total_delay = delays_lib.convolve(self._obs_delay, self._action_delay)
        self._obs_switch = resolve_switch(obs_delay_switch)
        if self._obs_switch is None:
            self._total_after = self._total_delay
            k_o = self._obs_delay.max_delay
        else:
            after = self._obs_switch[1]
            self._total_after = delays_lib.convolve(after, self._action_delay)
            k_o = max(self._obs_delay.max_delay, after.max_delay)
        self._obs_slots = k_o + 1  # observation ring size (covers both phases)
        self._history = int(action_history)
        self.auto_reset = bool(auto_reset)
        self.sim_reset = sim_reset
        self.record_delays = bool(record_delays)
        self._obs_size = None
        # The simulator's reset/step behind jit: jit caches their traces, so
        # an MJX model's Python is traced once per input signature however
        # often this wrapper is traced (shape queries, init, the train step);
        # inside an outer jit they are inlined, so nothing else changes.
        self._sim_reset_fn = jax.jit(lambda key: canonicalize(self.env.reset(key)))
        self._sim_step_fn = jax.jit(lambda s, a: canonicalize(self.env.step(s, a)))

    # ------------------------------------------------------------------ API
    @property
    def obs_delay(self) -> delays_lib.DelayDistribution:
        """The observation delay (before the switch, when there is one)."""
        return self._obs_delay

    @property
    def action_delay(self) -> delays_lib.DelayDistribution:
        return self._action_delay

    @property
    def total_delay(self) -> delays_lib.DelayDistribution:
        """``convolve(obs_delay, action_delay)``: the learner's target PMF
        (before the switch, when there is one)."""
        return self._total_delay

    @property
    def obs_delay_switch(self):
        """None, or ``(step, DelayDistribution)``: the observation delay from
        that env step (since the explicit reset) on."""
        return self._obs_switch

    def obs_delay_at(self, env_step: int) -> delays_lib.DelayDistribution:
        """The observation delay drawn for the packet created at ``env_step``
        (an env's steps since its explicit reset, counted across auto-resets)."""
        env_step = check_int("env_step", env_step, minimum=0)
        if self._obs_switch is not None and env_step >= self._obs_switch[0]:
            return self._obs_switch[1]
        return self._obs_delay

    def total_delay_at(self, env_step: int) -> delays_lib.DelayDistribution:
        """``convolve(obs_delay_at(env_step), action_delay)``."""
        env_step = check_int("env_step", env_step, minimum=0)
        if self._obs_switch is not None and env_step >= self._obs_switch[0]:
            return self._total_after
        return self._total_delay

    def with_clock(self, state: DelayState, clock) -> DelayState:
        """``state`` (one env's or a batch's) with its clock set to ``clock``
        (may be traced): an env reset for an evaluation at env step
        ``clock`` of training draws the delays in force then. Without a
        switch the clock does not exist and ``state`` is returned as is."""
        if self._obs_switch is None:
            return state
        q = state.delay
        return state.replace(delay=q.replace(
            clock=jnp.full_like(q.clock, jnp.asarray(clock, _I32))))

    @property
    def max_total_delay(self) -> int:
        """The largest total delay (observation + action) either phase reaches."""
        return max(self._total_delay.max_delay, self._total_after.max_delay)

    @property
    def obs_arrivals_size(self) -> int:
        """Length of ``info['obs_arrivals']``: the observation ring's size, K_o + 1."""
        return self._obs_slots

    @property
    def action_arrivals_size(self) -> int:
        """Length of ``info['action_arrivals']``: K_a + 1."""
        return self._action_delay.max_delay + 1

    @property
    def action_history(self) -> int:
        return self._history

    @property
    def episode_length(self) -> Optional[int]:
        """The simulator's time limit (from its ``EpisodeWrapper``), or None."""
        n = getattr(self.env, "episode_length", None)
        return None if n is None else int(n)

    @property
    def observation_size(self) -> int:
        if self._obs_size is None:
            # Brax's PipelineEnv.observation_size runs a reset eagerly (slow for
            # MJX); tracing it abstractly gives the same shape at no compute.
            obs = jax.eval_shape(self._sim_reset_fn, jax.ShapeDtypeStruct((2,), jnp.uint32)).obs
            if not hasattr(obs, "shape") or len(obs.shape) != 1:
                raise TypeError(f"DelayWrapper needs a flat array observation, got {obs!r}")
            self._obs_size = int(obs.shape[0])
        return self._obs_size

    @property
    def action_size(self) -> int:
        return int(self.env.action_size)

    @property
    def backend(self) -> str:
        return self.env.backend

    @property
    def unwrapped(self) -> Env:
        return self.env.unwrapped

    def __repr__(self) -> str:
        switch = ("" if self._obs_switch is None else
                  f", obs_delay_switch=({self._obs_switch[0]}, {self._obs_switch[1].name})")
        return (f"DelayWrapper({type(self.env.unwrapped).__name__}, obs_delay={self._obs_delay.name}, "
                f"action_delay={self._action_delay.name}, episode_length={self.episode_length}, "
                f"action_history={self._history}, auto_reset={self.auto_reset}, "
                f"sim_reset={self.sim_reset!r}{switch})")

    # ------------------------------------------------------------ internals
    @staticmethod
    def _draw(dist: delays_lib.DelayDistribution, u: jax.Array) -> jax.Array:
        """Inverse-CDF draw from one uniform ``u`` in [0, 1): P(d = k) = pmf[k]."""
        if dist.is_deterministic:
            return jnp.int32(dist.max_delay)
        cdf = np.cumsum(np.asarray(dist.pmf, np.float64))[:-1].astype(np.float32)
        return jnp.sum(u >= jnp.asarray(cdf)).astype(_I32)

    @staticmethod
    def _flags(sim: State):
        done = sim.done > 0
        trunc = jnp.asarray(sim.info.get("truncation", jnp.zeros((), _F32))) > 0
        trunc = trunc & done
        return done & ~trunc, trunc

    def _sim_reset(self, key) -> State:
        return self._sim_reset_fn(key)

    def _init_queues(self, sim: State, key, sim_init) -> DelayQueues:
        """Queues of a new episode whose simulator state is ``sim``."""
        ka, ko = self._action_delay.max_delay + 1, self._obs_slots
        obs = jnp.asarray(sim.obs, _F32)
        a = self.action_size
        empty = lambda n: jnp.full((n,), -1, _I32)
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
            history=jnp.zeros((self._history, a), _F32) if self._history else None,
            sim=dict(obs=sim.obs, reward=sim.reward, done=sim.done, metrics=sim.metrics,
                     info=sim.info),
            sim_init=sim_init,
            clock=None if self._obs_switch is None else jnp.zeros((), _I32),
            obs_switch_at=(None if self._obs_switch is None
                           else jnp.asarray(self._obs_switch[0], _I32)),
        )

    @staticmethod
    def _sim_state(pipeline_state, q: DelayQueues) -> State:
        return State(pipeline_state=pipeline_state, **q.sim)

    def _info(self, q: DelayQueues, *, env_reward, env_flags, terminated, truncated, next_obs,
              next_true_obs, next_history, d_o, d_a, obs_arrivals, action_arrivals) -> dict:
        t_now = q.t - 1  # index of the step just taken (-1 at reset)
        info = dict(
            obs_age=(t_now - q.held_sent).astype(_I32),
            action_age=(t_now - q.applied_sent).astype(_I32),
            true_obs=jnp.asarray(q.sim["obs"], _F32),
            env_reward=jnp.asarray(env_reward, _F32),
            env_terminated=jnp.asarray(env_flags[0], _F32),
            env_truncated=jnp.asarray(env_flags[1], _F32),
            env_stepped=jnp.asarray(env_flags[2], _F32),
            terminated=jnp.asarray(terminated, _F32),
            truncated=jnp.asarray(truncated, _F32),
            next_obs=jnp.asarray(next_obs, _F32),
            next_true_obs=jnp.asarray(next_true_obs, _F32),
            obs_arrivals=jnp.asarray(obs_arrivals, _I32),
            action_arrivals=jnp.asarray(action_arrivals, _I32),
        )
        if self._history:
            info["action_history"] = q.history
            info["next_action_history"] = next_history
        if self.record_delays:
            info["obs_delay_sample"] = jnp.asarray(d_o, _I32)
            info["action_delay_sample"] = jnp.asarray(d_a, _I32)
        return info

    # --------------------------------------------------------------- reset
    def reset(self, rng: jax.Array) -> DelayState:
        if jnp.issubdtype(jnp.asarray(rng).dtype, jax.dtypes.prng_key):
            rng = jax.random.key_data(rng)
        rng = jnp.asarray(rng, jnp.uint32)
        sim_key, delay_key = jax.random.split(rng)
        sim = self._sim_reset(sim_key)
        cache = self.auto_reset and self.sim_reset == "cached"
        q = self._init_queues(sim, delay_key, sim if cache else None)
        zero = jnp.zeros((), _F32)
        no_delay = jnp.zeros((), _I32)
        info = self._info(q, env_reward=zero, env_flags=(zero, zero, zero),
                          terminated=zero, truncated=zero,
                          next_obs=q.held_obs, next_true_obs=sim.obs, next_history=q.history,
                          d_o=no_delay, d_a=no_delay,
                          obs_arrivals=jnp.zeros((self._obs_slots,), _I32),
                          action_arrivals=jnp.zeros((self.action_arrivals_size,), _I32))
        return DelayState(pipeline_state=sim.pipeline_state, obs=q.held_obs, reward=zero,
                          done=zero, metrics=sim.metrics, info=info, delay=q)

    # ---------------------------------------------------------------- step
    def step(self, state: DelayState, action: jax.Array) -> DelayState:
        q: DelayQueues = state.delay
        if q is None:
            raise ValueError("DelayWrapper.step needs a state returned by DelayWrapper.reset/step")
        t = q.t
        fresh = self.auto_reset and self.sim_reset == "fresh"
        keys = jax.random.split(q.key, 3 if fresh else 2)
        key, k_draw = keys[0], keys[1]
        # One uniform per packet: the two delays of a step are independent.
        u = jax.random.uniform(k_draw, (2,), _F32)
        d_a = self._draw(self._action_delay, u[0])
        d_o = self._draw(self._obs_delay, u[1])
        if self._obs_switch is not None:  # drift: same uniform, the distribution of the clock
            d_o = jnp.where(q.clock >= q.obs_switch_at, self._draw(self._obs_switch[1], u[1]), d_o)
        a = jnp.reshape(jnp.asarray(action, _F32), (self.action_size,))

        # 1-2. action packet in, newest arrived action applied.
        ka = self._action_delay.max_delay + 1
        slot_a = jnp.arange(ka, dtype=_I32) == t % ka  # small metadata: one-hot writes
        act_buf = q.act_buf.at[t % ka].set(a)          # payload: in-place row write
        act_sent = jnp.where(slot_a, t, q.act_sent)
        act_arrive = jnp.where(slot_a, t + d_a, q.act_arrive)
        i_a, found_a, applied_sent = _newest_arrived(act_sent, act_arrive, t, q.applied_sent)
        applied = jnp.where(found_a, act_buf[i_a], q.applied)

        # 3. physics (frozen once the simulator is done).
        sim_prev = self._sim_state(state.pipeline_state, q)
        frozen = sim_prev.done > 0
        # (envs mutate state.info / metrics in place: jit hands them fresh containers)
        sim_next = self._sim_step_fn(sim_prev, applied)
        sim = _where(frozen, sim_prev, sim_next)
        env_reward = jnp.where(frozen, jnp.zeros((), _F32), sim.reward)
        term, trunc = self._flags(sim)

        # 4. observation packet out.
        ko = self._obs_slots
        slot_o = jnp.arange(ko, dtype=_I32) == t % ko
        obs_buf = q.obs_buf.at[t % ko].set(sim.obs)
        obs_sent = jnp.where(slot_o, t, q.obs_sent)
        obs_arrive = jnp.where(slot_o, t + d_o, q.obs_arrive)
        obs_reward = jnp.where(slot_o, env_reward, q.obs_reward)
        obs_term = jnp.where(slot_o, term, q.obs_term)
        obs_trunc = jnp.where(slot_o, trunc, q.obs_trunc)

        # 5. the agent takes the newest arrived packet.
        i_o, found_o, held_sent = _newest_arrived(obs_sent, obs_arrive, t, q.held_sent)
        held_obs = jnp.where(found_o, obs_buf[i_o], q.held_obs)
        held_term = jnp.where(found_o, obs_term[i_o], q.held_term)
        held_trunc = jnp.where(found_o, obs_trunc[i_o], q.held_trunc)
        # cum(new) - cum(old) == sum of the rewards of packets created in between.
        between = (obs_sent > q.held_sent) & (obs_sent <= held_sent)
        reward = jnp.sum(jnp.where(between, obs_reward, jnp.zeros((), _F32)))
        done = held_term | held_trunc

        # Arrival counts per delay, from this step's metadata (before any reset).
        obs_arrivals = _arrivals(obs_sent, obs_arrive, t)
        action_arrivals = _arrivals(act_sent, act_arrive, t)

        history = q.history
        if self._history:
            history = jnp.concatenate([history[1:], a[None]], axis=0)

        nq = DelayQueues(
            key=key, t=t + 1,
            act_buf=act_buf, act_sent=act_sent, act_arrive=act_arrive,
            applied=applied, applied_sent=applied_sent,
            obs_buf=obs_buf, obs_sent=obs_sent, obs_arrive=obs_arrive,
            obs_reward=obs_reward, obs_term=obs_term, obs_trunc=obs_trunc,
            held_obs=held_obs, held_sent=held_sent,
            held_term=held_term, held_trunc=held_trunc, history=history,
            sim=dict(obs=sim.obs, reward=sim.reward, done=sim.done, metrics=sim.metrics,
                     info=sim.info),
            sim_init=q.sim_init,
            clock=None if q.clock is None else q.clock + 1,
            obs_switch_at=q.obs_switch_at,
        )
        pipeline_state = sim.pipeline_state

        # 6. the agent's episode ended: reset simulator, queues and counters.
        if self.auto_reset:
            new_sim = self._sim_reset(keys[2]) if fresh else q.sim_init
            rq = self._init_queues(new_sim, key, None)
            pipeline_state = _where(done, new_sim.pipeline_state, pipeline_state)
            # Queues are reset by marking every slot empty (sent = -1). Payload
            # rows of empty slots are unreachable (every read is masked by the
            # metadata) and are overwritten before they become reachable, so
            # they are not cleared: that would cost a pass over the buffers.
            # The clock and the switch step run on across episodes.
            keep = dict(act_buf=nq.act_buf, obs_buf=nq.obs_buf, obs_reward=nq.obs_reward,
                        obs_term=nq.obs_term, obs_trunc=nq.obs_trunc, sim_init=None,
                        clock=nq.clock, obs_switch_at=nq.obs_switch_at)
            nq = _where(done, rq.replace(**keep), nq.replace(**keep))
            nq = nq.replace(act_buf=act_buf, obs_buf=obs_buf, obs_reward=obs_reward,
                            obs_term=obs_term, obs_trunc=obs_trunc, sim_init=q.sim_init)

        info = self._info(nq, env_reward=env_reward, env_flags=(term, trunc, ~frozen),
                          terminated=held_term, truncated=held_trunc,
                          next_obs=held_obs, next_true_obs=sim.obs, next_history=history,
                          d_o=d_o, d_a=d_a, obs_arrivals=obs_arrivals,
                          action_arrivals=action_arrivals)
        return DelayState(pipeline_state=pipeline_state, obs=nq.held_obs, reward=reward,
                          done=done.astype(_F32), metrics=sim.metrics, info=info, delay=nq)
