"""Gymnasium envs on the host: the names ``gym:<id>``, the spaces a learner
takes, and a batch of delayed envs stepped together.

A ``gym:<id>`` name is any id registered with Gymnasium (``gym:Hopper-v4``,
``gym:Pendulum-v1``; ids are case-sensitive, as Gymnasium's are). Each env
is built as ``gymnasium.make(id)`` (with ``max_episode_steps`` when a time
limit is given), its actions rescaled to ``[-1, 1]`` (the learner's range:
the zero action applied before the first arrives is the middle of the
env's range), then delayed by :class:`dadac_envs.gymnasium_delay.DelayedEnv`.

:class:`HostEnvs` steps ``count`` such envs through ``gymnasium.vector``
(sync, or async: one process per env) with the JAX transform's auto-reset
(:mod:`dadac_envs.delay_info`): after a step that ends an env's agent-side
episode, its observation and state keys are the new episode's, its reward,
flags and ``next_*`` keys the step's. Everything is numpy, float32 and
int32, shaped ``[count, ...]``.

An env delayed by nature (a device that reports its own transport,
:mod:`dadac_envs.gymnasium_delay`: ``obs_arrivals`` and ``action_arrivals``
in its ``reset`` info) is found when the batch is built
(:attr:`HostEnvs.reports_delays`); no delay is added to it and its reports
are passed on in ``reported_max_delay + 1`` bins.

What a learner cannot take is refused by name (:func:`check_spaces`): an
action space that is not a bounded ``Box``, an observation that is not a
flat ``Box`` vector (dicts, images).
"""

from __future__ import annotations

import difflib
from typing import Callable, Optional, Sequence

import numpy as np

from dadac_jax.core import delays as delays_lib
from dadac_jax.core import env_info
from dadac_jax.core.errors import ConfigError
from dadac_jax.core.validation import check_loss

__all__ = ["PREFIX", "VECTORIZATION", "is_gym", "canonical_name", "require", "gym_id",
           "check_registered", "make_simulator", "check_spaces", "time_limit", "delayed_env",
           "HostEnvs"]

PREFIX = "gym:"
#: How :class:`HostEnvs` steps its envs: in this process, or one process each.
VECTORIZATION = ("sync", "async")
INSTALL = 'pip install -e ".[gymnasium]"'


def is_gym(name) -> bool:
    """Whether ``name`` names a Gymnasium env (``gym:<id>``)."""
    return isinstance(name, str) and name.strip().lower().startswith(PREFIX)


def canonical_name(name: str) -> str:
    """``gym:<id>`` as written (the prefix lower-case, the id as given: Gymnasium's
    ids are case-sensitive); a ValueError for an empty id. Whether the id is
    registered is :func:`check_registered`'s (it needs Gymnasium)."""
    env_id = name.strip()[len(PREFIX):].strip()
    if not env_id:
        raise ValueError(f"env {name!r}: give a Gymnasium id after {PREFIX} (gym:Hopper-v4)")
    return PREFIX + env_id


def gym_id(name: str) -> str:
    """The Gymnasium id of ``gym:<id>``."""
    return canonical_name(name)[len(PREFIX):]


def require():
    """The ``gymnasium`` module, or a ConfigError with the install command."""
    try:
        import gymnasium
    except ImportError:
        raise ConfigError(f"gym: envs need Gymnasium, which is not installed: {INSTALL} "
                          "(MuJoCo tasks also need its mujoco extra: pip install "
                          "'gymnasium[mujoco]')") from None
    return gymnasium


def check_registered(name: str) -> str:
    """``name`` canonical, once its id is registered with Gymnasium; else a
    ConfigError naming it and the closest registered ids."""
    gym = require()
    name = canonical_name(name)
    env_id = gym_id(name)
    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=4, cutoff=0.6)
        hint = f"; closest: {', '.join(close)}" if close else ""
        raise ConfigError(f"env {name!r}: {env_id!r} is not a registered Gymnasium id{hint}")
    return name


def make_simulator(name: str, episode_length: Optional[int] = None, **kwargs):
    """The undelayed Gymnasium env of ``gym:<id>`` (``gymnasium.make``; a
    time limit of ``episode_length`` steps when given, else the id's own)."""
    gym = require()
    env_id = gym_id(check_registered(name))
    if episode_length is not None:
        kwargs["max_episode_steps"] = int(episode_length)
    try:
        return gym.make(env_id, disable_env_checker=True, **kwargs)
    except gym.error.DependencyNotInstalled as e:
        raise ConfigError(f"env {name!r} needs a package that is not installed: {e}") from None


def check_spaces(env, name: str) -> tuple[int, int]:
    """``(observation size, action size)`` of a Gymnasium env a learner can
    take; a ConfigError naming what it cannot: a discrete or unbounded
    action space, a dict, image or otherwise not flat observation."""
    gym = require()
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(act_space, gym.spaces.Box) or len(act_space.shape) != 1:
        raise ConfigError(f"env {name!r}: its action space {act_space} is not a flat Box; "
                          "the learner acts with continuous vectors")
    low, high = np.asarray(act_space.low, np.float64), np.asarray(act_space.high, np.float64)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
        raise ConfigError(f"env {name!r}: its action space {act_space} is unbounded or empty "
                          f"(low {low.tolist()}, high {high.tolist()}); the learner's actions "
                          "lie in [-1, 1] and are rescaled to the env's bounds")
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise ConfigError(f"env {name!r}: its observation space {obs_space} is not a flat Box "
                          "vector (dict and image observations are not taken); flatten it in "
                          "a wrapper first (gymnasium.wrappers.FlattenObservation)")
    if not np.issubdtype(obs_space.dtype, np.number):
        raise ConfigError(f"env {name!r}: its observations are {obs_space.dtype}, not numbers")
    return int(obs_space.shape[0]), int(act_space.shape[0])


def time_limit(env) -> Optional[int]:
    """The time limit of a Gymnasium env: its ``TimeLimit`` wrapper's, else its
    spec's ``max_episode_steps`` (None: it has none)."""
    from gymnasium.wrappers import TimeLimit

    inner = env
    while inner is not None:
        if isinstance(inner, TimeLimit):
            return int(inner._max_episode_steps)
        inner = getattr(inner, "env", None)
    return getattr(getattr(env, "spec", None), "max_episode_steps", None)


def _delayed(make: Callable, obs_delay, action_delay, action_history: int, record_delays: bool,
             reported_max_delay: Optional[int] = None, packet_ages: bool = False,
             losses=(0.0, 0.0), sensors=()):
    """One delayed env of ``make()`` (actions rescaled to [-1, 1]); ``losses``:
    ``(obs_loss, action_loss)``; ``sensors``: the sensor groups as
    :class:`~dadac_envs.gymnasium_delay.DelayedEnv` takes them."""
    from gymnasium.wrappers import RescaleAction

    from .gymnasium_delay import DelayedEnv

    env = RescaleAction(make(), np.float32(-1.0), np.float32(1.0))
    return DelayedEnv(env, obs_delay=obs_delay, action_delay=action_delay,
                      action_history=action_history, record_delays=record_delays,
                      reported_max_delay=reported_max_delay, packet_ages=packet_ages,
                      obs_loss=losses[0], action_loss=losses[1], sensor_groups=sensors)


def _sensors(groups) -> tuple:
    """The sensor groups (:class:`dadac_jax.core.delays.SensorGroup`) as the
    host wrapper takes them, in numpy: ``(name, start, stop, channel)``."""
    return tuple((g.name, g.start, g.stop, _channel(g.delay)) for g in groups)


def delayed_env(make: Callable, obs_delay=None, action_delay=None, *, action_history: int = 0,
                record_delays: bool = False, reported_max_delay: Optional[int] = None,
                packet_ages: bool = False, obs_loss: float = 0.0, action_loss: float = 0.0,
                sensor_delays=()):
    """One delayed Gymnasium env of ``make()``, as :class:`HostEnvs` builds each of its
    envs (actions rescaled to [-1, 1]; delays in any form
    :func:`dadac_jax.core.delays.resolve` takes; ``reported_max_delay`` for
    an env delayed by nature, packet loss and sensor groups,
    :class:`dadac_envs.gymnasium_delay.DelayedEnv`)."""
    obs_d, act_d = delays_lib.resolve(obs_delay), delays_lib.resolve(action_delay)
    losses = check_loss("obs_loss", obs_loss), check_loss("action_loss", action_loss)
    return _delayed(make, _channel(obs_d), _channel(act_d), action_history, record_delays,
                    reported_max_delay, packet_ages, losses,
                    _sensors(delays_lib.sensor_groups(sensor_delays)))


def _channel(dist: delays_lib.DelayDistribution):
    """What :class:`~dadac_envs.gymnasium_delay.DelayedEnv` takes of ``dist``,
    in numpy (an async vector env pickles it into processes without JAX):
    its PMF, or a Markov channel's :class:`~dadac_envs.host_channels.MarkovChannel`."""
    from .host_channels import MarkovChannel

    if isinstance(dist, delays_lib.MarkovDelay):
        return MarkovChannel(*(np.asarray(x, np.float64) for x in (
            dist.pmf, dist.pmfs, dist.transition, dist.stationary)))
    return np.asarray(dist.pmf, np.float64)


class _Maker:
    """A picklable ``() -> delayed env`` (async vector envs build each env in its process)."""

    def __init__(self, make, obs_pmf, action_pmf, action_history, record_delays,
                 reported_max_delay, packet_ages, losses, sensors=()):
        self.args = (make, obs_pmf, action_pmf, action_history, record_delays, reported_max_delay,
                     packet_ages, losses, sensors)

    def __call__(self):
        return _delayed(*self.args)


class HostEnvs:
    """``count`` delayed Gymnasium envs, stepped as one batch on the host.

    Args:
      make: ``() -> gymnasium.Env``, called once per env (the undelayed
        simulator, with its time limit).
      count: the number of envs.
      obs_delay, action_delay: anything :func:`dadac_jax.core.delays.resolve` takes.
      name: the env's name in messages (``gym:<id>``).
      action_history: H >= 0 (``info["action_history"]``).
      record_delays: the delays drawn, in ``info``.
      vectorization: ``"sync"`` (this process) or ``"async"`` (a process per env).
      reported_max_delay: K, the bins (``K + 1``) of the arrivals an env
        delayed by nature reports; required for such an env (whose delays
        must then be none), ignored for any other.
      packet_ages: the packets' ages in ``info`` (``obs_action_age`` and the
        ``next_*`` ages; DCAC reads them).
      obs_loss, action_loss: the probability in [0, 1) that a packet of the
        stream is lost.
      sensor_delays: sensor groups (what
        :func:`dadac_jax.core.delays.sensor_groups` takes), each range of
        observation components behind a delay of its own.

    The attributes the learner is built from are the JAX transform's:
    ``observation_size``, ``action_size``, ``obs_delay``, ``action_delay``,
    ``total_delay``, ``action_history``, ``obs_arrivals_size``,
    ``action_arrivals_size``, ``episode_length``; ``reports_delays`` says
    whether the envs are delayed by nature (then ``total_delay`` is only
    the delay added here, none, and the true one is unknown).
    """

    def __init__(self, make: Callable, count: int, obs_delay=None, action_delay=None, *,
                 name: str = "gym env", action_history: int = 0, record_delays: bool = False,
                 vectorization: str = "sync", reported_max_delay: Optional[int] = None,
                 packet_ages: bool = False, obs_loss: float = 0.0, action_loss: float = 0.0,
                 sensor_delays=()):
        gym = require()
        from .gymnasium_delay import reports_delays as in_info

        if vectorization not in VECTORIZATION:
            raise ConfigError(f"vectorization must be one of {VECTORIZATION}, got {vectorization!r}")
        self.name, self.count = name, int(count)
        self.obs_delay, self.action_delay = delays_lib.resolve(obs_delay), delays_lib.resolve(action_delay)
        self.total_delay = delays_lib.convolve(self.obs_delay, self.action_delay)
        self.action_history = int(action_history)
        self.packet_ages = bool(packet_ages)
        self.obs_loss, self.action_loss = (check_loss("obs_loss", obs_loss),
                                           check_loss("action_loss", action_loss))
        self.sensor_groups = delays_lib.sensor_groups(sensor_delays)
        probe = make()
        try:
            self.observation_size, self.action_size = check_spaces(probe, name)
            self.episode_length = time_limit(probe)
            try:
                self.reports_delays = in_info(probe.reset(seed=0)[1])
            except ValueError as e:
                raise ConfigError(f"env {name!r}: {e}") from None
        finally:
            probe.close()
        try:
            delays_lib.sensors.check_sensor_range(self.sensor_groups, self.observation_size)
        except ValueError as e:
            raise ConfigError(f"env {name!r}: {e}") from None
        if self.reports_delays:
            _check_delayed_by_nature(name, self.total_delay, reported_max_delay)
        else:
            reported_max_delay = None
        maker = _Maker(make, _channel(self.obs_delay), _channel(self.action_delay),
                       self.action_history, record_delays, reported_max_delay, self.packet_ages,
                       (self.obs_loss, self.action_loss), _sensors(self.sensor_groups))
        vector = gym.vector.SyncVectorEnv if vectorization == "sync" else gym.vector.AsyncVectorEnv
        # a process with JAX's threads must not fork: the workers start from a fresh server
        options = {} if vectorization == "sync" else {"context": "forkserver"}
        self.vector = vector([maker] * self.count, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
                             **options)
        self.obs_arrivals_size = len(self.obs_delay.pmf) if reported_max_delay is None else \
            reported_max_delay + 1
        self.action_arrivals_size = len(self.action_delay.pmf) if reported_max_delay is None else \
            reported_max_delay + 1

    def __repr__(self) -> str:
        return (f"HostEnvs({self.name}, count={self.count}, obs_delay={self.obs_delay.name}, "
                f"action_delay={self.action_delay.name})")

    def reset(self, seeds: Sequence[int]):
        """Every env's first observation ``[count, O]`` and ``info``, each env
        seeded with its int of ``seeds`` (its simulator and its delays)."""
        obs, info = self.vector.reset(seed=[int(s) for s in seeds])
        return _f32(obs), self._contract(info)

    def step(self, actions):
        """One step of every env with ``actions [count, A]`` in [-1, 1].

        Returns ``(obs, reward, done, info)``: ``obs`` and the state keys of
        ``info`` after any auto-reset, ``reward``, ``done`` and the step keys
        of the step that was taken (:mod:`dadac_envs.delay_info`)."""
        obs, reward, term, trunc, info = self.vector.step(np.asarray(actions, np.float32))
        done = np.logical_or(term, trunc)
        merged = self._contract(info)
        if done.any():
            final = self._contract(info["final_info"])
            for k in env_info.STEP_FIELDS:
                if k in merged:
                    mask = done.reshape((-1,) + (1,) * (merged[k].ndim - 1))
                    merged[k] = np.where(mask, final[k], merged[k])
        return _f32(obs), reward.astype(np.float32), done.astype(np.float32), merged

    @staticmethod
    def _contract(info: dict) -> dict:
        """The contract's keys of a vector env's ``info`` (its masks and
        other keys dropped), as float32 / int32."""
        out = {}
        for k, v in info.items():
            if k in env_info.BY_NAME:
                out[k] = np.asarray(v, np.int32 if k in _INT_KEYS else np.float32)
        return out

    def render(self):
        """Every env's frame (``render_mode="rgb_array"`` envs), a tuple."""
        return self.vector.render()

    def close(self) -> None:
        self.vector.close()


def _check_delayed_by_nature(name: str, added, reported_max_delay) -> None:
    if added.max_delay:
        raise ConfigError(f"env {name!r} is delayed by nature (its info reports obs_arrivals and "
                          "action_arrivals): no delay is simulated on top of it (the obs and "
                          f"action delays must be none; their total here is {added.name})")
    if reported_max_delay is None:
        raise ConfigError(f"env {name!r} is delayed by nature (its info reports obs_arrivals and "
                          "action_arrivals): give reported_max_delay, the largest delay its "
                          "reports are counted up to")


_INT_KEYS = frozenset({"obs_age", "action_age", "obs_arrivals", "action_arrivals",
                       "obs_delay_sample", "action_delay_sample", "obs_action_age",
                       "next_obs_age", "next_obs_action_age", "sensor_ages",
                       "sensor_delay_samples"})


def _f32(x) -> np.ndarray:
    return np.asarray(x, np.float32)
