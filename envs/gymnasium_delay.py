"""Random observation and action delays for Gymnasium envs, on the host, in plain Python.

:class:`DelayedEnv` is the host-side counterpart of :class:`dadac_envs.delay.DelayWrapper`
(the jittable Brax transform): the same delivery rules (docs/design.md
section 3) and the same ``info`` contract (:mod:`dadac_jax.core.env_info`).
The trainer's host loop (:mod:`dadac_jax.training.host`) delays a Gymnasium
env with it, and the throughput benchmark's peers step it. Per agent step
``t`` (``t = 0, 1, ...`` within an episode):

1. The agent's action ``a_t`` becomes a packet with delay ``d_a ~ P_a`` that
   reaches the simulator at step ``t + d_a``.
2. The simulator applies the newest arrived action (largest send step); if no
   newer one arrived it keeps the previous one; before the episode's first
   action arrives it applies zeros.
3. Physics advances one env step. Once the inner env has terminated or been
   truncated, physics is frozen: the inner env is not stepped again and the
   env reward is 0.
4. The simulator sends an observation packet (observation, the step's env
   reward, terminated and truncated flags) with delay ``d_o ~ P_o``; while
   frozen it re-sends a copy of its final packet, each copy with its own delay.
5. The agent holds the newest arrived packet (largest creation step); a packet
   older than the held one is dropped when it arrives; if nothing newer
   arrived it keeps the held one. Its reward is the difference of the
   cumulative rewards of the new and the old held packet, computed as the sum
   of the env rewards of the packets created in between (all still buffered),
   so over each episode the agent's rewards sum to the env's rewards.
6. The agent's episode ends (``terminated`` / ``truncated`` returned) at the
   step it receives a packet carrying a flag; ``reset`` then resets the inner
   env, both queues and all counters.

At ``reset`` the initial observation is delivered at once (it counts as
created at step -1; the zero action counts as sent at step -1), so
``obs_age`` / ``action_age`` in ``info`` follow the same conventions as the
JAX transform. ``truncated`` is reported only when ``terminated`` is not (the
convention of Brax's ``EpisodeWrapper``).

``info`` holds the keys of :mod:`dadac_envs.delay_info` (the JAX
transform's), as numpy values: ``obs_age``, ``action_age``, ``true_obs``,
``env_reward``, ``env_terminated``, ``env_truncated``, ``env_stepped``,
``terminated``, ``truncated``, ``next_obs``, ``next_true_obs``,
``obs_arrivals`` / ``action_arrivals`` (per delay, the packets that arrived
this step, dropped ones included), ``action_history`` /
``next_action_history`` with ``action_history=H > 0``, ``obs_action_age``,
``next_obs_age`` and ``next_obs_action_age`` with ``packet_ages`` (each
packet then carries the send step of the action that produced it), and the
two delays drawn with ``record_delays``; ``obs_lost`` / ``action_lost`` with
packet loss. There is no auto-reset inside the wrapper
(Gymnasium's caller resets, e.g. a vector env), so each ``next_*`` key
equals its current counterpart; a vector env's ``final_info`` keeps them
across its reset.

Delays: each stream's PMF (index = delay in agent steps) comes from ``None``
(no delay), an int ``k`` (fixed delay), a probability vector, or any object
with a ``.pmf`` attribute (e.g. a :class:`dadac_jax.core.delays.DelayDistribution`).
Each step draws the action delay, then the observation delay, by inverse CDF
from one ``Generator.random()`` each (no draw for a deterministic stream).
A Markov channel (:class:`MarkovChannel`, or a
:class:`dadac_jax.core.delays.MarkovDelay`) draws its packet's delay from the
PMF of its link state; then each Markov channel's link state takes its step
(action's, then observation's), one ``random()`` each. The link states are
drawn from their stationary distributions whenever the delay generator is
seeded (at construction and at ``reset(seed=...)``) and run on across
episodes, as in the JAX transform.
``delay_source`` replaces the draws with a callable returning
``(action_delay, obs_delay)``: a way to replay a recorded delay sequence.

Loss (``obs_loss``, ``action_loss``): after the delays and the link moves,
each stream with loss draws one more ``random()`` (action's, then
observation's); below the probability, its packet is lost: it never arrives
nor counts as an arrival; it is reported lost (``info[...]_lost`` = 1) when
its ring slot comes round again, ``K + 1`` steps after it was sent; its
reward reaches the agent with the next packet delivered. As in the JAX transform.

Sensor groups (``sensor_groups``): ranges of observation components, each
behind a delay of its own, as in the JAX transform
(:mod:`dadac_envs.sensor_queues`). After the losses, each group draws its
packet's delay (one ``random()`` each, in the groups' order; none for a
fixed delay), then each Markov group's link moves. Per group the agent
holds the newest arrived packet; the delivered observation is the
observation channel's with each group's components its held packet's;
``info["sensor_ages"]`` holds the groups' ages.

Delayed by nature: an env that is itself delayed (a real device behind a
network) reports its own transport in the ``info`` of ``reset`` and of every
``step``: ``obs_arrivals`` and ``action_arrivals``, per delay in steps the
packets that arrived (index = delay), and optionally ``obs_age`` /
``action_age``. With ``reported_max_delay=K`` the wrapper adds no delay of
its own (both delays must be none) and passes those reports on, folded into
``K + 1`` bins (a delay above ``K`` counted at ``K``: the estimator's window);
the ages the env reports, else 0. The observation, reward and flags are the
env's own, as delivered.

Only numpy and gymnasium are imported here: this module works without JAX.
"""

from __future__ import annotations

from typing import Callable, Optional, Tuple

import gymnasium as gym
import numpy as np

from .host_channels import LOST, SUM_TOLERANCE, MarkovChannel, Stream, as_pmf, check_loss

__all__ = ["DelayedEnv", "MarkovChannel", "as_pmf", "reports_delays", "REPORTED_KEYS", "SUM_TOLERANCE"]

#: The ``info`` keys an env delayed by nature reports (module docstring).
REPORTED_KEYS = ("obs_arrivals", "action_arrivals")


def reports_delays(info: dict) -> bool:
    """Whether an env's ``info`` (of its ``reset``) reports its own delays:
    ``obs_arrivals`` and ``action_arrivals`` both (a ValueError naming the
    missing one when only one is there)."""
    have = [k for k in REPORTED_KEYS if k in info]
    if len(have) == 1:
        missing = next(k for k in REPORTED_KEYS if k not in info)
        raise ValueError(f"the env reports {have[0]!r} in its info but not {missing!r}: an env "
                         "delayed by nature reports the arrivals of both streams")
    return bool(have)


def _fold(counts, bins: int, key: str) -> np.ndarray:
    """A reported arrival count vector folded into ``bins`` (longer delays in the last)."""
    c = np.asarray(counts)
    if c.ndim != 1 or c.size == 0 or not np.all(np.isfinite(c)) or np.any(c < 0):
        raise ValueError(f"info[{key!r}] must be a non-empty vector of counts >= 0 (index = "
                         f"delay in steps), got {counts!r}")
    out = np.zeros(bins, np.int32)
    n = min(c.size, bins)
    out[:n] = c[:n]
    out[-1] += int(np.sum(c[bins:]))
    return out


def _delay_rng(seed: Optional[int]) -> np.random.Generator:
    """The delay draws' generator of ``seed``: a stream of its own, not the
    one Gymnasium seeds the inner env's ``np_random`` with from the same int."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0xDE1A,)))


class DelayedEnv(gym.Wrapper):
    """Delays the observations and/or actions of a Gymnasium env.

    Args:
      env: the simulator (with its own time limit, e.g. from ``gym.make``).
      obs_delay, action_delay: see :func:`as_pmf`.
      seed: seed of the delay ``numpy.random.Generator`` (``reset(seed=s)``
        reseeds it from ``s``, apart from the inner env's own generator).
      delay_source: optional callable ``() -> (action_delay, obs_delay)``
        used instead of drawing; each value must lie in ``0..max_delay`` of
        its stream.
      action_history: H >= 0: ``info["action_history"]`` holds the last H
        actions sent, oldest first (zeros before the first).
      record_delays: also put the delays of each step into ``info``
        (``obs_delay_sample``, ``action_delay_sample``).
      reported_max_delay: K: ``env`` is delayed by nature and reports its
        own arrivals (module docstring), passed on in ``K + 1`` bins; the
        wrapper's delays must then be none.
      packet_ages: report ``obs_action_age`` (the held packet's creation step
        minus the send step of the action that produced it) and the
        ``next_*`` ages (not for an env delayed by nature).
      obs_loss, action_loss: the probability in [0, 1) that a packet of the
        stream is lost (module docstring, "Loss").
      sensor_groups: ``(name, start, stop, delay)`` per group, ``delay`` as
        ``obs_delay`` takes it (module docstring, "Sensor groups"); checked
        by :func:`dadac_jax.core.delays.sensor_groups` where JAX is there.
    """

    def __init__(self, env: gym.Env, obs_delay=None, action_delay=None, *,
                 seed: Optional[int] = None,
                 delay_source: Optional[Callable[[], Tuple[int, int]]] = None,
                 action_history: int = 0, record_delays: bool = False,
                 reported_max_delay: Optional[int] = None, packet_ages: bool = False,
                 obs_loss: float = 0.0, action_loss: float = 0.0, sensor_groups=()):
        super().__init__(env)
        self.packet_ages = bool(packet_ages)
        self.obs_loss = check_loss("obs_loss", obs_loss)
        self.action_loss = check_loss("action_loss", action_loss)
        self._obs = Stream(obs_delay)
        self._act = Stream(action_delay)
        self._groups = [(str(name), int(start), int(stop), Stream(delay))
                        for name, start, stop, delay in sensor_groups]
        size = int(np.prod(env.observation_space.shape))
        # the range check of dadac_jax.core.delays.sensors.check_sensor_range, without JAX
        for name, start, stop, _ in self._groups:
            if not 0 <= start < stop <= size:
                raise ValueError(f"sensor group {name!r} ({start}:{stop}) is out of range: the "
                                 f"observation has {size} components (0:{size})")
        if self._groups and (self.obs_loss or delay_source is not None or
                             reported_max_delay is not None):
            raise ValueError("sensor groups delay parts of the observation this wrapper "
                             "simulates: they do not combine with obs_loss, a delay_source or "
                             "an env delayed by nature")
        if reported_max_delay is not None:
            if isinstance(reported_max_delay, bool) or not isinstance(
                    reported_max_delay, (int, np.integer)) or reported_max_delay < 0:
                raise ValueError(f"reported_max_delay must be an int >= 0, got "
                                 f"{reported_max_delay!r}")
            if self._obs.max_delay or self._act.max_delay:
                raise ValueError("an env delayed by nature reports its own delays: the wrapper "
                                 "adds none (obs_delay and action_delay must be None), got "
                                 f"obs max delay {self._obs.max_delay}, action max delay "
                                 f"{self._act.max_delay}")
            if packet_ages:
                raise ValueError("packet_ages: an env delayed by nature reports its arrivals, "
                                 "not its packets' action ages; they are given for the delays "
                                 "this wrapper simulates")
            if self.obs_loss or self.action_loss:
                raise ValueError("an env delayed by nature loses its own packets: the wrapper "
                                 f"adds no loss, got obs_loss={self.obs_loss}, "
                                 f"action_loss={self.action_loss}")
            reported_max_delay = int(reported_max_delay)
        self.reported_max_delay = reported_max_delay
        self._inner_info: dict = {}
        self._seed_delays(seed)
        self._delay_source = delay_source
        self.record_delays = bool(record_delays)
        if isinstance(action_history, bool) or not isinstance(action_history, (int, np.integer)) \
                or action_history < 0:
            raise ValueError(f"action_history must be an int >= 0, got {action_history!r}")
        self.action_history = int(action_history)
        space = env.action_space
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"DelayedEnv needs a Box action space, got {space!r}")
        self._zero_action = np.zeros(space.shape, space.dtype)
        self._t = None  # None until reset

    # ------------------------------------------------------------------ API
    @property
    def obs_delay_pmf(self) -> np.ndarray:
        return self._obs.pmf.copy()

    @property
    def action_delay_pmf(self) -> np.ndarray:
        return self._act.pmf.copy()

    @property
    def total_delay_pmf(self) -> np.ndarray:
        """PMF of obs delay + action delay (the learner's target PMF)."""
        return np.convolve(self._obs.pmf, self._act.pmf)

    @property
    def obs_link(self) -> Optional[int]:
        """A Markov observation channel's link state (the one its next packet
        is sent in); None for another channel."""
        return self._obs.link

    @property
    def action_link(self) -> Optional[int]:
        """The same for the action channel."""
        return self._act.link

    @property
    def obs_arrivals_size(self) -> int:
        """Length of ``info["obs_arrivals"]``: the largest observation delay + 1
        (``reported_max_delay + 1`` for an env delayed by nature)."""
        return self._obs.size if self.reported_max_delay is None else self.reported_max_delay + 1

    @property
    def action_arrivals_size(self) -> int:
        """Length of ``info["action_arrivals"]``: the largest action delay + 1
        (``reported_max_delay + 1`` for an env delayed by nature)."""
        return self._act.size if self.reported_max_delay is None else self.reported_max_delay + 1

    def __repr__(self) -> str:
        return (f"DelayedEnv({self.env!r}, obs_max_delay={self._obs.max_delay}, "
                f"action_max_delay={self._act.max_delay})")

    # --------------------------------------------------------------- reset
    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        if seed is not None:
            self._seed_delays(seed)
        obs, self._inner_info = self.env.reset(seed=seed, options=options)
        obs = np.array(obs, copy=True)
        if self.reported_max_delay is not None and not reports_delays(self._inner_info):
            raise ValueError("the env was said to be delayed by nature (reported_max_delay) but "
                             f"its reset info reports neither of {REPORTED_KEYS}")
        ka, ko = self._act.size, self._obs.size
        self._t = 0
        # action stream (ring buffer indexed by send step % size)
        self._act_buf = [self._zero_action] * ka
        self._act_sent = [-1] * ka
        self._act_arrive = [0] * ka
        self._applied = self._zero_action
        self._applied_sent = -1
        # observation stream (ring buffer indexed by creation step % size)
        self._obs_buf = [obs] * ko
        self._obs_sent = [-1] * ko
        self._obs_arrive = [0] * ko
        self._obs_reward = [0.0] * ko
        self._obs_term = [False] * ko
        self._obs_trunc = [False] * ko
        self._held_obs = obs
        self._held_sent = -1
        self._held_term = False
        self._held_trunc = False
        # the send step of the action that produced each packet, the held one
        # and the simulator's current observation (-1: the zero action)
        self._obs_act_sent = [-1] * ko
        self._held_act_sent = -1
        self._carry = 0.0  # rewards of lost packets newer than the held one, out of the ring
        self._sim_act_sent = -1
        # per sensor group: its ring (sent, arrive, components) and held packet
        self._sensor_rings = [dict(buf=[None] * g[3].size, sent=[-1] * g[3].size,
                                   arrive=[0] * g[3].size, held=obs[g[1]:g[2]].copy(),
                                   held_sent=-1) for g in self._groups]
        self._sensor_drawn = [0] * len(self._groups)
        # simulator
        self._sim_obs = obs
        self._sim_term = False
        self._sim_trunc = False
        self._frozen = False
        self._history = np.zeros((self.action_history,) + self._zero_action.shape,
                                 self._zero_action.dtype)
        return obs, self._info(0.0, False, 0, 0, np.zeros(ko, np.int32), np.zeros(ka, np.int32))

    def _seed_delays(self, seed: Optional[int]) -> None:
        """A new delay generator of ``seed``; the Markov channels' link states
        drawn from it (action's, then observation's), from their stationary
        distributions."""
        self._rng = _delay_rng(seed)
        self._act.start(self._rng)
        self._obs.start(self._rng)
        for *_, stream in self._groups:
            stream.start(self._rng)

    # ---------------------------------------------------------------- step
    def _draw(self) -> Tuple[int, int]:
        if self._delay_source is not None:
            d_a, d_o = self._delay_source()
            d_a, d_o = int(d_a), int(d_o)
            if not (0 <= d_a <= self._act.max_delay and 0 <= d_o <= self._obs.max_delay):
                raise ValueError(f"delay_source gave (action {d_a}, obs {d_o}); allowed "
                                 f"0..{self._act.max_delay} and 0..{self._obs.max_delay}")
            return d_a, d_o
        d_a, d_o = self._act.draw(self._rng), self._obs.draw(self._rng)
        self._act.move(self._rng)
        self._obs.move(self._rng)
        return d_a, d_o

    def _lost(self, p: float) -> bool:
        return p > 0 and self._rng.random() < p

    @staticmethod
    def _arrivals(sent: list, arrive: list, t: int) -> np.ndarray:
        """Per delay, the packets of a ring that arrive at step ``t`` (empty slots never count)."""
        counts = np.zeros(len(sent), np.int32)
        for s, a in zip(sent, arrive):
            if s >= 0 and a == t:
                counts[a - s] += 1
        return counts

    def step(self, action):
        if self._t is None:
            raise RuntimeError("DelayedEnv.step called before reset")
        t = self._t
        d_a, d_o = self._draw()
        lost_a, lost_o = self._lost(self.action_loss), self._lost(self.obs_loss)

        # 1-2. action packet in, newest arrived action applied.
        a = np.array(action, dtype=self._zero_action.dtype, copy=True).reshape(self._zero_action.shape)
        i = t % self._act.size
        found_lost = {"action_lost": int(self._act_sent[i] >= 0 and self._act_arrive[i] == LOST),
                      "action_loss_sample": int(lost_a), "obs_loss_sample": int(lost_o)}
        self._act_buf[i], self._act_sent[i] = a, t
        self._act_arrive[i] = LOST if lost_a else t + d_a
        best, pick = self._applied_sent, -1
        for j, s in enumerate(self._act_sent):
            if s > best and self._act_arrive[j] <= t:
                best, pick = s, j
        if pick >= 0:
            self._applied, self._applied_sent = self._act_buf[pick], best

        # 3. physics, frozen once the simulator is done.
        stepped = not self._frozen
        if self._frozen:
            env_reward = 0.0
        else:
            obs, r, term, trunc, self._inner_info = self.env.step(self._applied)
            self._sim_obs = np.array(obs, copy=True)
            self._sim_act_sent = self._applied_sent
            env_reward = float(r)
            self._sim_term = bool(term)
            self._sim_trunc = bool(trunc) and not self._sim_term
            self._frozen = self._sim_term or self._sim_trunc

        # 4. observation packet out (the reward of a lost packet newer than the
        # held one, whose slot this one takes, is carried to the next delivery).
        i = t % self._obs.size
        found_lost["obs_lost"] = int(self._obs_sent[i] >= 0 and self._obs_arrive[i] == LOST)
        if self._obs_sent[i] > self._held_sent:
            self._carry += self._obs_reward[i]
        self._obs_buf[i], self._obs_sent[i] = self._sim_obs, t
        self._obs_arrive[i] = LOST if lost_o else t + d_o
        self._obs_reward[i], self._obs_term[i], self._obs_trunc[i] = \
            env_reward, self._sim_term, self._sim_trunc
        self._obs_act_sent[i] = self._sim_act_sent

        # 5. the agent takes the newest arrived packet.
        old = self._held_sent
        best, pick = old, -1
        for j, s in enumerate(self._obs_sent):
            if s > best and self._obs_arrive[j] <= t:
                best, pick = s, j
        reward = 0.0
        if pick >= 0:
            self._held_obs = self._obs_buf[pick]
            self._held_term, self._held_trunc = self._obs_term[pick], self._obs_trunc[pick]
            self._held_sent = best
            self._held_act_sent = self._obs_act_sent[pick]
            # cum(new) - cum(old) == sum of the rewards of the packets in between.
            for j, s in enumerate(self._obs_sent):
                if old < s <= best:
                    reward += self._obs_reward[j]
            reward, self._carry = reward + self._carry, 0.0
        if self._groups:
            self._step_sensors(t)
        if self.action_history:
            self._history = np.concatenate([self._history[1:], a[None]], axis=0)
        self._t = t + 1
        info = self._info(env_reward, stepped, d_o, d_a,
                          self._arrivals(self._obs_sent, self._obs_arrive, t),
                          self._arrivals(self._act_sent, self._act_arrive, t), found_lost)
        return self._held_obs, reward, self._held_term, self._held_trunc, info

    def _step_sensors(self, t: int) -> None:
        """Each group's packet of step ``t`` out, its newest arrived one held
        (the observation stream's rules), the held observation stitched."""
        drawn = [stream.draw(self._rng) for *_, stream in self._groups]
        for *_, stream in self._groups:
            stream.move(self._rng)
        held = np.array(self._held_obs, copy=True)
        for (_, start, stop, stream), ring, d in zip(self._groups, self._sensor_rings, drawn):
            i = t % stream.size
            ring["buf"][i], ring["sent"][i], ring["arrive"][i] = self._sim_obs[start:stop], t, t + d
            for j, s in enumerate(ring["sent"]):
                if s > ring["held_sent"] and ring["arrive"][j] <= t:
                    ring["held"], ring["held_sent"] = ring["buf"][j], s
            held[start:stop] = ring["held"]
        self._held_obs, self._sensor_drawn = held, drawn

    def _info(self, env_reward: float, stepped: bool, d_o: int, d_a: int, obs_arrivals,
              action_arrivals, found_lost=None) -> dict:
        t_now = self._t - 1  # index of the step just taken (-1 at reset)
        info = {"obs_age": t_now - self._held_sent, "action_age": t_now - self._applied_sent,
                "true_obs": self._sim_obs, "env_reward": env_reward,
                "env_terminated": float(self._sim_term), "env_truncated": float(self._sim_trunc),
                "env_stepped": float(stepped),
                "terminated": float(self._held_term), "truncated": float(self._held_trunc),
                "next_obs": self._held_obs, "next_true_obs": self._sim_obs,
                "obs_arrivals": obs_arrivals, "action_arrivals": action_arrivals}
        for key, p in (("action_lost", self.action_loss), ("obs_lost", self.obs_loss)):
            if p > 0:
                info[key] = (found_lost or {}).get(key, 0)
                if self.record_delays:
                    drawn = key.replace("_lost", "_loss_sample")
                    info[drawn] = (found_lost or {}).get(drawn, 0)
        if self._groups:
            info["sensor_ages"] = np.array([t_now - r["held_sent"] for r in self._sensor_rings],
                                           np.int32)
            if self.record_delays:
                info["sensor_delay_samples"] = np.array(self._sensor_drawn, np.int32)
        if self.reported_max_delay is not None:
            self._reported(info, stepped)
        if self.action_history:
            info["action_history"] = self._history
            info["next_action_history"] = self._history
        if self.packet_ages:
            age = self._held_sent - self._held_act_sent
            info["obs_action_age"] = age
            info["next_obs_age"], info["next_obs_action_age"] = info["obs_age"], age
        if self.record_delays:
            info["obs_delay_sample"] = d_o
            info["action_delay_sample"] = d_a
            for key, stream in (("obs_link", self._obs), ("action_link", self._act)):
                if stream.markov:
                    info[key] = stream.link  # the one its next packet is sent in
        return info

    def _reported(self, info: dict, stepped: bool) -> None:
        """An env delayed by nature: its own arrivals (none reported while the
        wrapper holds it frozen) and ages in ``info``."""
        bins, inner = self.reported_max_delay + 1, self._inner_info
        for key in REPORTED_KEYS:
            if key not in inner:
                raise ValueError(f"the env delayed by nature reports no {key!r} in its info "
                                 "this step: it reports both streams' arrivals every step")
            fresh = stepped or self._t == 0  # the step's (or the reset's) own report
            info[key] = _fold(inner[key], bins, key) if fresh else np.zeros(bins, np.int32)
        for key in ("obs_age", "action_age"):
            info[key] = int(inner.get(key, 0))
