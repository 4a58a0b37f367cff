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
6. The agent's episode ends (``done = 1``) at the step it receives a packet
   carrying a flag. Only then are the simulator, both queues and all counters
   reset (with ``auto_reset=True``, in the same step, Brax style).

Every packet arrives within ``max_delay`` steps: each stream is a ring buffer
of ``max_delay + 1`` slots (:mod:`dadac_envs.delay_queues`, which also says
how the agent's reward is summed without float32 cancellation).

Delays are drawn per env and per packet from the key in the state (inverse
CDF of one uniform per packet; the key is split every step): identical keys
give identical runs, vmapped envs with different keys draw independently.

Conventions (``t`` = index of the step being taken, the reset state is "step
-1"): the initial observation counts as created at step -1 and delivered at
once; the zero action counts as sent at step -1. Hence ``obs_age`` is
``t - creation step`` of the held packet (0 at reset and with no delay; ``k``
once ``t >= k - 1`` under a fixed delay ``k``) and ``action_age`` is
``t - send step`` of the applied action. The ``state.info`` keys, and what
they describe around an auto-reset: :mod:`dadac_envs.delay_info`.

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
old delays. Without a switch both fields are None (no leaves) and the step
draws from ``obs_delay`` alone. ``obs_delay`` and ``total_delay`` are the
distributions before the switch; :meth:`DelayWrapper.obs_delay_at` and
:meth:`DelayWrapper.total_delay_at` give those in force at an env step.
(The int32 clock wraps after 2**31 steps of one env.)

Markov channels (:class:`dadac_jax.core.delays.MarkovDelay`) and loss
(``obs_loss``, ``action_loss``), docs/design.md sections 2.1 and 3.2.1: the
queues hold each Markov channel's link state (drawn from the stationary
distribution at the explicit reset, running on across auto-resets) and, with
observation loss, the rewards of lost packets (``obs_carry``); a lost packet
arrives at :data:`dadac_envs.delay_queues.LOST`, never. Their uniforms come
from ``fold_in`` of the step's draw key, so a run without them draws what it
drew before they existed.

Sensor groups (``sensor_delays``, docs/design.md section 3.2.2): ranges of
observation components, each behind a delay of its own
(:mod:`dadac_envs.sensor_queues`). The delivered observation is the
observation channel's with each group's components its newest arrived
packet's; the reward and the episode flags travel with the observation
channel, whose delay (``obs_delay``) is that of the components in no group.
``info["sensor_ages"]`` holds each group's age. Groups do not combine with
observation loss or an observation-delay switch (refused).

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

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from .interface import Env, State
from flax import struct

from dadac_jax.core import delays as delays_lib
from dadac_jax.core.validation import check_int, check_loss

from .canonical import canonicalize
from .delay_info import STEP_INFO_KEYS, held_packet_ages, step_info
from .delay_queues import (PAYLOAD_FIELDS, DelayQueues, arrivals, deliver, draw_delay, empty_queues,
                           draw_losses, expired_lost, first_links, next_links, send_action,
                           send_observation, where_tree)
from .sensor_queues import empty_sensors, keep_links, step_sensors, stitch

__all__ = ["DelayWrapper", "DelayState", "DelayQueues", "canonicalize", "SIM_RESET_MODES",
           "PAYLOAD_FIELDS", "STEP_INFO_KEYS", "resolve_switch"]

SIM_RESET_MODES = ("fresh", "cached")

_F32 = jnp.float32
_I32 = jnp.int32


@struct.dataclass
class DelayState(State):
    """A Brax ``State`` whose ``delay`` field holds the transform's queues.

    ``pipeline_state`` is the simulator's physics state (not delayed), ``obs``
    the delivered observation, ``reward`` the agent's reward, ``done`` the end
    of the agent's episode (float32), ``metrics`` the simulator's metrics.
    """

    delay: Optional[DelayQueues] = None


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


class DelayWrapper(Env):
    """Delays the observations and/or actions of a (time-limited) Brax env.

    Args:
      env: the simulator, an unbatched Brax ``Env`` whose ``done`` is its
        termination or time limit and whose ``info['truncation']`` (if present,
        as with :class:`dadac_envs.interface.EpisodeWrapper`) marks the time limit.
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
      packet_ages: each observation packet also carries the send step of
        the action that produced it (the one applied in the physics step that
        made it; while frozen, the final packet's), and ``info`` reports
        ``obs_action_age`` and the ``next_obs_age`` / ``next_obs_action_age``
        before any auto-reset (:mod:`dadac_envs.delay_info`).
      obs_loss, action_loss: the probability, in [0, 1), that a packet of the
        stream is lost (never arrives), independently per packet, on top of
        its delay (the module docstring, "Loss").
      sensor_delays: sensor groups, each a
        :class:`dadac_jax.core.delays.SensorGroup` or what
        :func:`dadac_jax.core.delays.parse_sensor_group` takes
        (``"camera=0:3=fixed:4"``); the module docstring, "Sensor groups".

    ``reset(rng)`` takes a raw ``uint32[2]`` key (a typed key is converted);
    ``reset``/``step`` are unbatched: ``jax.vmap`` them for many envs.
    """

    def __init__(self, env: Env, obs_delay=None, action_delay=None, *,
                 action_history: int = 0, auto_reset: bool = True,
                 sim_reset: str = "fresh", record_delays: bool = False,
                 obs_delay_switch=None, packet_ages: bool = False, obs_loss: float = 0.0,
                 action_loss: float = 0.0, sensor_delays=()):
        action_history = check_int("action_history", action_history, minimum=0)
        self.obs_loss = check_loss("obs_loss", obs_loss)
        self.action_loss = check_loss("action_loss", action_loss)
        if sim_reset not in SIM_RESET_MODES:
            raise ValueError(f"sim_reset must be one of {SIM_RESET_MODES}, got {sim_reset!r}")
        self.env = env
        self._obs_delay = delays_lib.resolve(obs_delay)
        self._action_delay = delays_lib.resolve(action_delay)
        self._total_delay = delays_lib.convolve(self._obs_delay, self._action_delay)
        self._obs_switch = resolve_switch(obs_delay_switch)
        self._channels = (self._action_delay, self._obs_delay)
        if self._obs_switch is not None and (
                isinstance(self._obs_delay, delays_lib.MarkovDelay)
                or isinstance(self._obs_switch[1], delays_lib.MarkovDelay)):
            raise ValueError("obs_delay_switch switches between independent delays: a Markov "
                             f"observation channel ({self._obs_delay.name!r} -> "
                             f"{self._obs_switch[1].name!r}) does not switch")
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
        self.packet_ages = bool(packet_ages)
        self._obs_size = None
        self._sensors = delays_lib.sensor_groups(sensor_delays)
        if self._sensors:
            for name, value in (("obs_loss", self.obs_loss), ("obs_delay_switch", self._obs_switch)):
                if value:
                    raise ValueError(f"sensor groups ({', '.join(g.spec for g in self._sensors)}) "
                                     f"do not combine with {name}={value!r}: the groups' packets "
                                     "are neither lost nor switched")
        # The simulator's reset/step behind jit: jit caches their traces, so
        # an MJX model's Python is traced once per input signature however
        # often this wrapper is traced (shape queries, init, the train step);
        # inside an outer jit they are inlined, so nothing else changes.
        self._sim_reset_fn = jax.jit(lambda key: canonicalize(self.env.reset(key)))
        self._sim_step_fn = jax.jit(lambda s, a: canonicalize(self.env.step(s, a)))
        if self._sensors:  # a range past the observation, refused before anything compiles
            delays_lib.sensors.check_sensor_range(self._sensors, self.observation_size)

    # ------------------------------------------------------------------ API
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
    def sensor_groups(self) -> tuple:
        """The sensor groups (:class:`dadac_jax.core.delays.SensorGroup`),
        ordered by their first component: the order of ``info["sensor_ages"]``."""
        return self._sensors

    @property
    def loss_keys(self) -> tuple:
        """The ``info`` keys counting lost packets: ``action_lost`` and/or
        ``obs_lost``, for the streams that lose packets."""
        return tuple(k for k, p in (("action_lost", self.action_loss), ("obs_lost", self.obs_loss))
                     if p > 0)

    @property
    def _loss_info_keys(self) -> tuple:
        """The ``info`` keys of the losses: :attr:`loss_keys`, and with
        ``record_delays`` the draws (``*_loss_sample``)."""
        drawn = tuple(k.replace("_lost", "_loss_sample") for k in self.loss_keys)
        return self.loss_keys + (drawn if self.record_delays else ())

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
                f"sim_reset={self.sim_reset!r}{switch}"
                f"{', packet_ages=True' if self.packet_ages else ''}"
                f"{f', obs_loss={self.obs_loss}' if self.obs_loss else ''}"
                f"{f', action_loss={self.action_loss}' if self.action_loss else ''}"
                f"{''.join(f', sensor {g.spec}' for g in self._sensors)})")

    # ------------------------------------------------------------ internals
    @staticmethod
    def _flags(sim: State):
        done = sim.done > 0
        trunc = jnp.asarray(sim.info.get("truncation", jnp.zeros((), _F32))) > 0
        trunc = trunc & done
        return done & ~trunc, trunc

    def _sim_reset(self, key) -> State:
        return self._sim_reset_fn(key)

    def _init_queues(self, sim: State, key, sim_init, links=(None, None),
                     sensor_key=None) -> DelayQueues:
        """Queues of a new episode whose simulator state is ``sim``
        (``sensor_key``: at an explicit reset, the key the Markov sensor
        groups' first link states are drawn with)."""
        q = empty_queues(sim, key, sim_init, action_slots=self._action_delay.max_delay + 1,
                         obs_slots=self._obs_slots, action_size=self.action_size,
                         history=self._history,
                         switch_at=None if self._obs_switch is None else self._obs_switch[0],
                         packet_ages=self.packet_ages, links=links,
                         obs_loss=self.obs_loss > 0)
        if not self._sensors:
            return q
        return q.replace(sensors=empty_sensors(q.held_obs, self._sensors, sensor_key))

    @staticmethod
    def _sim_state(pipeline_state, q: DelayQueues) -> State:
        return State(pipeline_state=pipeline_state, **q.sim)

    def _info(self, q: DelayQueues, **values) -> dict:
        """:func:`dadac_envs.delay_info.step_info` of this wrapper."""
        return step_info(q, history=self._history, record_delays=self.record_delays,
                         packet_ages=self.packet_ages, **values)

    def _draw_delays(self, q: DelayQueues, key):
        """``(d_a, d_o, links)``: the delays of this step's action and
        observation packets, from one uniform each (the observation delay
        from the distribution of the queues' clock; a Markov channel's from
        its link state's PMF), and the channels' link states for the next
        step (one more uniform each, from a stream of their own)."""
        # One uniform per packet: the two delays of a step are independent.
        u = jax.random.uniform(key, (2,), _F32)
        d_a = draw_delay(self._action_delay, u[0], q.act_link)
        d_o = draw_delay(self._obs_delay, u[1], q.obs_link)
        if self._obs_switch is not None:  # drift: same uniform, the distribution of the clock
            d_o = jnp.where(q.clock >= q.obs_switch_at, draw_delay(self._obs_switch[1], u[1]), d_o)
        return d_a, d_o, next_links(self._channels, (q.act_link, q.obs_link), key)

    def _physics(self, pipeline_state, q: DelayQueues, applied):
        """Step 3: the simulator applies ``applied``, frozen once it is done.
        Returns ``(sim, frozen, env_reward, terminated, truncated)``."""
        sim_prev = self._sim_state(pipeline_state, q)
        frozen = sim_prev.done > 0
        # (envs mutate state.info / metrics in place: jit hands them fresh containers)
        sim_next = self._sim_step_fn(sim_prev, applied)
        sim = where_tree(frozen, sim_prev, sim_next)
        env_reward = jnp.where(frozen, jnp.zeros((), _F32), sim.reward)
        term, trunc = self._flags(sim)
        return sim, frozen, env_reward, term, trunc

    def _reset_ended(self, q: DelayQueues, nq: DelayQueues, done, keys, pipeline_state):
        """Step 6: where the agent's episode ended (``done``), the simulator,
        queues and counters of a new episode; else ``nq`` as it is. ``q``:
        the queues before the step, ``keys``: the step's split of its key
        (``keys[2]`` resets a fresh simulator). Returns the queues and the
        simulator's pipeline state."""
        new_sim = self._sim_reset(keys[2]) if self.sim_reset == "fresh" else q.sim_init
        rq = self._init_queues(new_sim, nq.key, None)  # the key runs on across episodes
        if self._sensors:  # a Markov group's link runs on too
            rq = rq.replace(sensors=keep_links(rq.sensors, nq.sensors))
        pipeline_state = where_tree(done, new_sim.pipeline_state, pipeline_state)
        # Queues are reset by marking every slot empty (sent = -1). Payload
        # rows of empty slots are unreachable (every read is masked by the
        # metadata) and are overwritten before they become reachable, so
        # they are not cleared: that would cost a pass over the buffers.
        # The clock and the switch step run on across episodes.
        keep = dict(act_buf=nq.act_buf, obs_buf=nq.obs_buf, obs_reward=nq.obs_reward,
                    obs_term=nq.obs_term, obs_trunc=nq.obs_trunc, sim_init=None,
                    clock=nq.clock, obs_switch_at=nq.obs_switch_at,
                    act_link=nq.act_link, obs_link=nq.obs_link)
        reset = where_tree(done, rq.replace(**keep), nq.replace(**keep))
        reset = reset.replace(act_buf=nq.act_buf, obs_buf=nq.obs_buf, obs_reward=nq.obs_reward,
                              obs_term=nq.obs_term, obs_trunc=nq.obs_trunc, sim_init=q.sim_init)
        return reset, pipeline_state

    # --------------------------------------------------------------- reset
    def reset(self, rng: jax.Array) -> DelayState:
        if jnp.issubdtype(jnp.asarray(rng).dtype, jax.dtypes.prng_key):
            rng = jax.random.key_data(rng)
        rng = jnp.asarray(rng, jnp.uint32)
        sim_key, delay_key = jax.random.split(rng)
        sim = self._sim_reset(sim_key)
        cache = self.auto_reset and self.sim_reset == "cached"
        q = self._init_queues(sim, delay_key, sim if cache else None,
                              first_links(self._channels, delay_key), delay_key)
        zero = jnp.zeros((), _F32)
        no_delay = jnp.zeros((), _I32)
        info = self._info(q, env_reward=zero, env_flags=(zero, zero, zero),
                          terminated=zero, truncated=zero,
                          next_obs=q.held_obs, next_true_obs=sim.obs, next_history=q.history,
                          d_o=no_delay, d_a=no_delay, next_ages=held_packet_ages(q, q.t - 1),
                          obs_arrivals=jnp.zeros((self._obs_slots,), _I32),
                          action_arrivals=jnp.zeros((self.action_arrivals_size,), _I32),
                          losses={k: jnp.zeros((), _I32) for k in self._loss_info_keys},
                          d_sensors=jnp.zeros((len(self._sensors),), _I32))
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
        d_a, d_o, links = self._draw_delays(q, k_draw)
        lost_a, lost_o = draw_losses((self.action_loss, self.obs_loss), k_draw)
        a = jnp.reshape(jnp.asarray(action, _F32), (self.action_size,))

        # 1-2. action packet in, newest arrived action applied.
        action_slots = self._action_delay.max_delay + 1
        losses = {}  # the packets found lost this step (their slots come round again)
        if lost_a is not None:
            losses["action_lost"] = expired_lost(q.act_sent, q.act_arrive, t)
        if lost_o is not None:
            losses["obs_lost"] = expired_lost(q.obs_sent, q.obs_arrive, t)
        if self.record_delays:  # this step's packets lost or not
            for name, lost in (("action_loss_sample", lost_a), ("obs_loss_sample", lost_o)):
                if lost is not None:
                    losses[name] = lost.astype(_I32)
        act = send_action(q, t, a, d_a, action_slots, lost_a)
        # 3. physics (frozen once the simulator is done).
        sim, frozen, env_reward, term, trunc = self._physics(state.pipeline_state, q, act.applied)
        # 4. observation packet out (with packet ages, stamped with the send
        # step of the action that produced it: the final packet's while frozen).
        sim_act_sent = (None if q.sim_act_sent is None
                        else jnp.where(frozen, q.sim_act_sent, act.applied_sent))
        obs = send_observation(q, t, sim.obs, env_reward, term, trunc, d_o, self._obs_slots,
                               sim_act_sent, lost_o)
        # 5. the agent takes the newest arrived packet.
        held, reward, carry = deliver(q, obs, t)
        obs = obs._replace(obs_carry=carry)
        sensors, d_sensors = q.sensors, None
        if self._sensors:  # each group's packet out, its newest arrived one held
            sensors, d_sensors = step_sensors(q.sensors, self._sensors, t, sim.obs, k_draw)
            held = held._replace(held_obs=stitch(held.held_obs, sensors, self._sensors))
        done = held.held_term | held.held_trunc

        # Arrival counts per delay, from this step's metadata (before any reset).
        obs_arrivals = arrivals(obs.obs_sent, obs.obs_arrive, t)
        action_arrivals = arrivals(act.act_sent, act.act_arrive, t)

        history = q.history
        if self._history:
            history = jnp.concatenate([history[1:], a[None]], axis=0)

        nq = DelayQueues(
            key=key, t=t + 1, **act._asdict(), **obs._asdict(), **held._asdict(), history=history,
            sim=dict(obs=sim.obs, reward=sim.reward, done=sim.done, metrics=sim.metrics,
                     info=sim.info),
            sim_init=q.sim_init,
            clock=None if q.clock is None else q.clock + 1,
            obs_switch_at=q.obs_switch_at,
            sim_act_sent=sim_act_sent,
            act_link=links[0], obs_link=links[1], sensors=sensors,
        )
        next_ages = held_packet_ages(nq, t)  # before any reset
        pipeline_state = sim.pipeline_state

        # 6. the agent's episode ended: reset simulator, queues and counters.
        if self.auto_reset:
            nq, pipeline_state = self._reset_ended(q, nq, done, keys, pipeline_state)

        info = self._info(nq, env_reward=env_reward, env_flags=(term, trunc, ~frozen),
                          terminated=held.held_term, truncated=held.held_trunc,
                          next_obs=held.held_obs, next_true_obs=sim.obs, next_history=history,
                          d_o=d_o, d_a=d_a, next_ages=next_ages, obs_arrivals=obs_arrivals,
                          action_arrivals=action_arrivals, losses=losses, d_sensors=d_sensors)
        return DelayState(pipeline_state=pipeline_state, obs=nq.held_obs, reward=reward,
                          done=done.astype(_F32), metrics=sim.metrics, info=info, delay=nq)
