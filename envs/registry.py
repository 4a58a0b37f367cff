"""The registry of delayed environments: names, sizes and ``make``.

Registered names (:func:`names`): the Brax MJX tasks ``humanoid``, ``ant``,
``halfcheetah``, ``hopper``, ``walker2d``, ``reacher`` (``brax.envs``,
``backend='mjx'``), ``pendulum`` (pure JAX, Gymnasium Pendulum-v1, see
:mod:`dadac_envs.pendulum`) and ``point`` (pure JAX, a 1-D reach task for tests and
quick comparisons, :mod:`dadac_envs.point`), and MuJoCo Playground's DM Control
Suite as ``playground:<Task>`` (``playground:CheetahRun``; the extra
``[playground]``, see :mod:`dadac_envs.playground`). Each simulator is wrapped in
:class:`dadac_envs.interface.EpisodeWrapper` for its time limit (truncation), then in
:class:`dadac_envs.delay.DelayWrapper`.

Defaults: ``episode_length=None`` means the env's own default (1000 for the
Brax and Playground tasks, 200 for pendulum, 25 for point). ``sim_reset=None`` means ``"fresh"`` for
the pure-JAX envs (a new random initial state each episode, cheap) and ``"cached"`` for
the MJX and Playground tasks (Brax's approach: each env restores the initial state of its
last explicit ``reset``; recomputing an MJX reset every step under ``vmap``
would cost about as much as the step itself).
"""

from __future__ import annotations

import functools
from typing import Callable, Dict, NamedTuple, Optional

from dadac_jax.core.errors import ConfigError
from dadac_jax.core.validation import check_int, check_loss
from . import host, playground
from .interface import EpisodeWrapper
from .delay import SIM_RESET_MODES, STEP_INFO_KEYS, DelayState, DelayWrapper, canonicalize, resolve_switch
from .pendulum import Pendulum
from .point import PointReach

__all__ = ["make", "make_simulator", "names", "canonical_name", "describe", "EnvInfo", "DelayWrapper", "DelayState",
           "Pendulum", "PointReach", "canonicalize", "STEP_INFO_KEYS", "BRAX_ENVS", "BRAX_SIZES",
           "DEFAULT_EPISODE_LENGTH"]

#: Registered name -> the name in ``brax.envs``.
BRAX_ENVS: Dict[str, str] = {
    "humanoid": "humanoid",
    "ant": "ant",
    "halfcheetah": "halfcheetah",
    "hopper": "hopper",
    "walker2d": "walker2d",
    "reacher": "reacher",
}

#: Brax's conventional time limit for its tasks.
DEFAULT_EPISODE_LENGTH = 1000

#: ``(observation size, action size)`` of each MJX task as Brax builds it by
#: default: what :func:`describe` reports without building the model (a real
#: build checks it, tests/envs/test_envs_mjx.py).
BRAX_SIZES: Dict[str, tuple] = {
    "humanoid": (244, 17),
    "ant": (27, 8),
    "halfcheetah": (17, 6),
    "hopper": (11, 3),
    "walker2d": (17, 6),
    "reacher": (11, 2),
}


def _pure_jax(cls) -> Callable:
    def build(**kwargs):
        return cls(**kwargs), cls.episode_length, "fresh"

    return build


def _brax(name: str) -> Callable:
    def build(**kwargs):
        from brax import envs as brax_envs  # slow import: only when asked for

        kwargs.setdefault("backend", "mjx")
        return brax_envs.get_environment(BRAX_ENVS[name], **kwargs), DEFAULT_EPISODE_LENGTH, "cached"

    return build


_REGISTRY: Dict[str, Callable] = {"pendulum": _pure_jax(Pendulum), "point": _pure_jax(PointReach),
                                  **{n: _brax(n) for n in BRAX_ENVS}}


def names() -> list[str]:
    """The env names :func:`make` accepts (the Playground tasks whether or
    not Playground is installed)."""
    return sorted(_REGISTRY) + playground.names()


def canonical_name(name) -> str:
    """The registered spelling of ``name`` (matched case-insensitively); a
    ``ValueError`` naming it when it is not registered. A Gymnasium name
    ``gym:<id>`` keeps its id as written (:func:`dadac_envs.host.canonical_name`;
    whether it is registered is :func:`dadac_envs.host.check_registered`'s)."""
    if host.is_gym(name):
        return host.canonical_name(name)
    if playground.is_playground(name):
        return playground.canonical_name(name)
    if not isinstance(name, str) or name.strip().lower() not in _REGISTRY:
        raise ValueError(f"unknown env {name!r}; valid: {', '.join(names())}, or gym:<a "
                         "Gymnasium id>")
    return name.strip().lower()


def _refuse_host(name: str) -> None:
    if host.is_gym(name):
        raise ConfigError(f"env {name!r} is a Gymnasium env, stepped on the host: make builds "
                          "the compiled envs (dadac_envs.host.HostEnvs delays Gymnasium envs, "
                          "and dadac_jax.train trains on them)")


def make_simulator(name: str, episode_length: Optional[int] = None, **kwargs):
    """The undelayed simulator: the raw env in its time limit
    (:class:`dadac_envs.interface.EpisodeWrapper`).

    Returns ``(env, default_sim_reset)``. ``kwargs`` go to the env constructor
    (``brax.envs.get_environment`` for the MJX tasks, the task's config
    overrides for a Playground task).
    """
    key = canonical_name(name)
    _refuse_host(key)
    if episode_length is not None:
        episode_length = check_int("episode_length", episode_length)
    if playground.is_playground(key):
        raw, default_length = playground.make(key, **kwargs)
        default_reset = "cached"
    else:
        raw, default_length, default_reset = _REGISTRY[key](**kwargs)
    length = default_length if episode_length is None else episode_length
    return EpisodeWrapper(raw, length, 1), default_reset


class EnvInfo(NamedTuple):
    """What :func:`describe` says of a registered env."""

    name: str
    obs_size: int  #: length of the (undelayed) observation vector
    action_size: int
    episode_length: int  #: the default time limit, in env steps
    kind: str  #: ``"mjx"`` (a Brax MJX task), ``"playground"`` or ``"pure-jax"``


@functools.lru_cache(maxsize=None)
def describe(name: str, build: bool = False) -> EnvInfo:
    """Sizes and defaults of the env ``name``, without running it.

    An MJX or Playground task's sizes are :data:`BRAX_SIZES` or
    :data:`envs.playground.DM_CONTROL_SIZES` (building its model takes
    seconds; Playground need not be installed); ``build=True``, and every
    pure-JAX env, take the observation size from ``jax.eval_shape`` of the
    simulator's ``reset`` (shapes only: nothing is compiled or run).
    """
    import jax

    key = canonical_name(name)
    kind = ("mjx" if key in BRAX_ENVS else "playground" if playground.is_playground(key)
            else "pure-jax")
    known = BRAX_SIZES.get(key) or (playground.sizes(key) if kind == "playground" else None)
    if known and not build:
        length = playground.DEFAULT_EPISODE_LENGTH if kind == "playground" else DEFAULT_EPISODE_LENGTH
        return EnvInfo(name=key, obs_size=known[0], action_size=known[1], episode_length=length,
                       kind=kind)
    sim, _ = make_simulator(key)
    state = jax.eval_shape(sim.reset, jax.random.PRNGKey(0))
    return EnvInfo(name=key, obs_size=int(state.obs.shape[-1]), action_size=int(sim.action_size),
                   episode_length=int(sim.episode_length), kind=kind)


def make(name: str, obs_delay=None, action_delay=None, episode_length: Optional[int] = None,
         action_history: int = 0, auto_reset: bool = True, sim_reset: Optional[str] = None,
         record_delays: bool = False, obs_delay_switch=None, packet_ages: bool = False,
         obs_loss: float = 0.0, action_loss: float = 0.0, sensor_delays=(),
         **kwargs) -> DelayWrapper:
    """A delayed env (unbatched; ``jax.vmap`` its ``reset``/``step``).

    Args:
      name: one of :func:`names` (matched case-insensitively).
      obs_delay, action_delay: None (no delay), a name (``"gamma"``,
        ``"double_gaussian"``, ``"uniform"``, ``"fixed:3"``, ``"uniform:1:4"``),
        a PMF list (index = delay) or a ``DelayDistribution``.
      episode_length: the time limit in env steps; None = the env's default
        (1000 for Brax and Playground tasks, 200 for pendulum, 25 for point).
      action_history: H >= 0, puts the last H actions sent in
        ``info['action_history']``.
      auto_reset: Brax-style reset in the step where the agent's episode ends.
      sim_reset: ``"fresh"`` or ``"cached"``; None = the env's default
        (pure-JAX envs ``"fresh"``, MJX tasks ``"cached"``).
      record_delays: put the per-step delay draws in ``info`` (for tests).
      obs_delay_switch: None, or ``(step, delay)`` (``delay`` in any form
        ``obs_delay`` takes): from that step of each env (counted since its
        explicit reset, across auto-resets) the observation delay is drawn
        from ``delay`` (:class:`envs.delay.DelayWrapper`, "Drift").
      packet_ages: each observation packet carries the send step of the
        action that produced it; ``info`` reports the ages (DCAC reads them).
      obs_loss, action_loss: the probability in [0, 1) that a packet of the
        stream is lost (:class:`envs.delay.DelayWrapper`, "Loss").
      sensor_delays: sensor groups, ranges of observation components each
        behind a delay of its own (``"camera=0:3=fixed:4"``;
        :class:`envs.delay.DelayWrapper`, "Sensor groups").
      **kwargs: passed to the env constructor.
    """
    key = canonical_name(name)
    _refuse_host(key)
    if episode_length is not None:
        episode_length = check_int("episode_length", episode_length)
    action_history = check_int("action_history", action_history, minimum=0)
    if sim_reset is not None and sim_reset not in SIM_RESET_MODES:
        raise ValueError(f"sim_reset must be one of {SIM_RESET_MODES} or None, got {sim_reset!r}")
    # Resolve delays before building the (slow) simulator so bad specs fail fast.
    from dadac_jax.core import delays

    obs_d, act_d = delays.resolve(obs_delay), delays.resolve(action_delay)
    switch = resolve_switch(obs_delay_switch)
    obs_loss, action_loss = check_loss("obs_loss", obs_loss), check_loss("action_loss", action_loss)
    sensors = delays.sensor_groups(sensor_delays)
    sim, default_reset = make_simulator(key, episode_length, **kwargs)
    return DelayWrapper(sim, obs_d, act_d, action_history=action_history, auto_reset=auto_reset,
                        sim_reset=sim_reset or default_reset, record_delays=record_delays,
                        obs_delay_switch=switch, packet_ages=packet_ages, obs_loss=obs_loss,
                        action_loss=action_loss, sensor_delays=sensors)
