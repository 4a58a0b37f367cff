"""What to train and for how long: :class:`TrainConfig` (it holds a :class:`LearnerConfig`)."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple, Optional

from dadac_jax.agent import dcac, delay_estimation
from dadac_jax.agent.learner_config import LearnerConfig
from dadac_jax.core import delays as delays_lib
from dadac_jax.core.config_fields import config_field
from dadac_jax.core.errors import ConfigError, option
from dadac_jax.core.validation import check_int, check_loss, check_number

__all__ = ["TrainConfig", "Delays", "WARMUP_ACTIONS", "LAYOUTS", "VECTORIZATIONS", "INT32_MAX",
           "parse_delay_switch", "FORMAT_VERSION"]

#: The format of a saved config (``config.json``, the checkpoint record) that
#: :meth:`TrainConfig.to_dict` writes, under ``"format"``
#: (:mod:`dadac_jax.config.serialization` reads it back).
FORMAT_VERSION = 5

#: The largest value the trainer's int32 step and update counters hold.
INT32_MAX = 2**31 - 1
#: ``TrainConfig.warmup_actions`` values: uniform random actions, or the initial policy.
WARMUP_ACTIONS = ("uniform", "policy")
#: ``TrainConfig.layout`` values: how a run splits over devices (:mod:`dadac_jax.training.layout`).
LAYOUTS = ("auto", "env", "seed")
#: ``TrainConfig.vectorization`` values: how a Gymnasium run steps its envs.
VECTORIZATIONS = ("sync", "async")


class Delays(NamedTuple):
    """A config's delay distributions."""

    obs: delays_lib.DelayDistribution
    action: delays_lib.DelayDistribution
    total: delays_lib.DelayDistribution  # convolve(obs, action): the learner's target PMF


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """What to train and for how long. Shapes and counts are static.

    Attributes:
      env: a registered env name (``envs.names()``).
      obs_delay / action_delay: a delay name (``"gamma"``, ``"fixed:3"``), a
        PMF tuple or None (no delay).
      episode_length: None = the env's default time limit.
      num_envs: environments stepped together (one vector step).
      total_steps: env steps per seed (summed over the num_envs envs).
      utd: gradient updates per env step (1.0 in the paper).
      warmup_steps: env steps before learning, with ``warmup_actions``.
      warmup_actions: ``"uniform"`` (actions uniform in [-1, 1]) or
        ``"policy"`` (the initial policy acts, sampled; the authors' code).
      replay_size: replay capacity in transitions per seed (capped at
        total_steps); split evenly over the envs.
      replay_capacity: replay slots per env, when fixed (a resumed run keeps
        its saved replay's); None: ``min(replay_size, total_steps) / num_envs``.
      chunk_steps: env steps per compiled chunk (host touched in between).
      eval_every / eval_episodes: deterministic evaluation on the delayed env
        every ``eval_every`` env steps and at the end (0 = never).
      checkpoint_every: env steps between checkpoints (0 = only at the end).
      seeds / seed: seeds ``seed .. seed + seeds - 1``, vmapped together.
      assumed_delay: the total delay the learner is told (its target PMF,
        a baseline's history), when not the env's (None): a misspecified
        delay. ``delay_model="known"`` only.
      delay_forgetting / delay_prior: the delay estimator's forgetting per env
        step and Dirichlet prior (``learner.delay_model="estimated"`` only;
        :mod:`dadac_jax.agent.delay_estimation`).
      obs_delay_switch: ``"STEP:DELAY"``: the env's observation delay becomes
        ``DELAY`` from env step ``STEP`` (per seed) on, inside the compiled
        program; None: no switch.
      layout: how the run splits over devices (all of every process's under
        ``jax.distributed``): ``"env"`` splits env and replay rows over them
        (``num_envs`` a multiple of the device count; the learner replicated,
        its gradients all-reduced), ``"seed"`` whole seeds per device
        (``seeds`` a multiple; no gradient traffic), ``"auto"`` env where
        ``num_envs`` divides over the devices, else seed, else (one process
        only) the largest device count that divides (:mod:`dadac_jax.training.layout`).
      vectorization: how a Gymnasium run (``gym:<id>``) steps its envs:
        ``"sync"``, one after another in this process, or ``"async"``, a
        process each, all at once (``gymnasium.vector``); the same episodes
        either way.
      learner: the learner's config (algorithm, nets, hyperparameters).
      env_kwargs: extra keyword arguments for ``envs.make`` as (key, value) pairs.
    """

    env: str = config_field("humanoid", "a registered env name", cli=False)
    obs_delay: Any = config_field("double_gaussian", "observation delay: "
                             + ", ".join(delays_lib.names()), kind="delay")
    action_delay: Any = config_field(None, "action delay, the same forms", kind="delay", none_means="none")
    control_period_ms: Optional[float] = config_field(
        None, "milliseconds per agent step: the period of every delay given in milliseconds "
        "(ms:DELAY) that does not give its own (ms:DELAY@PERIOD)", none_means="no delay in ms")
    obs_loss: float = config_field(0.0, "the probability, in [0, 1), that an observation packet "
                                   "is lost (never arrives), on top of its delay")
    action_loss: float = config_field(0.0, "the probability, in [0, 1), that an action packet is "
                                      "lost")
    sensor_delays: tuple = config_field(
        (), "NAME=START:STOP=DELAY: observation components START..STOP-1 behind a delay of "
        "their own (any delay spec; repeat the flag for each group); the observation delay is "
        "that of the other components, the reward and the episode flags",
        cli_name="sensor-delay", kind="sensors", none_means="none")
    episode_length: Optional[int] = config_field(None, "time limit in env steps",
                                           none_means="the env's own")
    num_envs: int = config_field(1, "envs stepped together")
    total_steps: int = config_field(1_000_000, "env steps per seed", cli_name="steps")
    utd: float = config_field(1.0, "gradient updates per env step")
    warmup_steps: int = config_field(10_000, "env steps before learning", cli_name="warmup")
    warmup_actions: str = config_field("uniform", "warm-up actions: uniform in [-1, 1], or the initial "
                                  "policy's", choices=WARMUP_ACTIONS)
    replay_size: int = config_field(1_000_000, "replay capacity per seed (at most the env steps)")
    replay_capacity: Optional[int] = config_field(None, "replay slots per env, when pinned", cli=False)
    chunk_steps: int = config_field(1_000, "env steps per compiled chunk")
    eval_every: int = config_field(10_000, "env steps between evaluations (0: none)")
    eval_episodes: int = config_field(10, "episodes per evaluation")
    checkpoint_every: int = config_field(50_000, "env steps between checkpoints (0: at the end only)")
    seeds: int = config_field(1, "independent seeds trained in one program (vmapped)")
    seed: int = config_field(0, "first seed; the seeds are seed .. seed + seeds - 1")
    assumed_delay: Any = config_field(
        None, "the total-delay distribution the learner is told, when it is not the env's "
        "(a misspecified delay; the same forms as the observation delay)", kind="delay",
        none_means="the env's true total delay")
    delay_forgetting: float = config_field(
        1.0, "with an estimated delay model: each env step weighs the delay counts seen so far by "
        "F, in (0, 1] (1: keep all; below 1 the estimate follows a drifting delay, memory about "
        "1/(1-F) env steps)")
    delay_prior: float = config_field(1.0, "with an estimated delay model: the Dirichlet prior count "
                                 "of every delay 0..K")
    obs_delay_switch: Optional[str] = config_field(
        None, "STEP:DELAY: the observation delay becomes DELAY at env step STEP (a drifting "
        "delay; the learner is not told)", none_means="no switch")
    layout: str = config_field(
        "auto", "how the run splits over devices: env (env and replay rows over every device, "
        "learner replicated, gradients all-reduced), seed (whole seeds per device, no gradient "
        "traffic), auto (env if num_envs divides over the devices, else seed)", choices=LAYOUTS)
    vectorization: str = config_field(
        "sync", "how a Gymnasium run's envs step: sync (one after another, in this process) or "
        "async (a process each, all at once)", choices=VECTORIZATIONS)
    learner: LearnerConfig = config_field(LearnerConfig, "the learner", cli=False, factory=True)
    env_kwargs: tuple = config_field((), "extra envs.make arguments", cli=False)

    def __post_init__(self):
        import dadac_envs as envs_lib  # the registry's names (the env itself is built by make_env)

        object.__setattr__(self, "env", envs_lib.canonical_name(self.env))  # or a ValueError naming it
        check_number("control_period_ms", self.control_period_ms, low=0.0, allow_none=True)
        for name in ("obs_delay", "action_delay", "assumed_delay"):
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
            object.__setattr__(self, name, self._with_period(name, getattr(self, name)))
            delays_lib.resolve(getattr(self, name))  # raises on a bad name or PMF
        for name in ("num_envs", "total_steps", "replay_size", "chunk_steps", "seeds",
                     "eval_episodes"):
            check_int(name, getattr(self, name))
        for name in ("warmup_steps", "eval_every", "checkpoint_every", "seed"):
            check_int(name, getattr(self, name), minimum=0)
        for name in ("replay_capacity", "episode_length"):
            check_int(name, getattr(self, name), allow_none=True)
        check_number("utd", self.utd, low=0.0)
        for name in ("obs_loss", "action_loss"):
            check_loss(name, getattr(self, name))
        self._check_sensor_delays()
        self._check_iteration()
        self._check_counters()
        try:
            delays_lib.convolve(delays_lib.resolve(self.obs_delay),
                                delays_lib.resolve(self.action_delay))
        except ValueError as e:
            raise ValueError(f"total delay (obs_delay + action_delay): {e}") from None
        self._check_delay_estimation()
        self._check_dcac()
        if self.layout not in LAYOUTS:
            raise ValueError(f"unknown layout {self.layout!r}; valid: {', '.join(LAYOUTS)}")
        if self.warmup_actions not in WARMUP_ACTIONS:
            raise ValueError(f"unknown warmup_actions {self.warmup_actions!r}; valid: "
                             f"{', '.join(WARMUP_ACTIONS)}")
        self._check_vectorization()
        if self.replay_per_env < 2:
            raise ValueError(f"replay_size {self.replay_size} leaves under 2 transitions per env "
                             f"with num_envs={self.num_envs}")

    def _with_period(self, name: str, spec):
        """A delay in milliseconds given without its period (``ms:DELAY``)
        with ``control_period_ms``'s (``ms:DELAY@PERIOD``), so the saved
        config says it whole; a spec whose own period differs is refused."""
        if self.control_period_ms is None or not isinstance(spec, str) \
                or not spec.strip().lower().startswith("ms:"):
            return spec
        _, at, period = spec.strip().rpartition("@")
        if not at:
            return f"{spec.strip()}@{self.control_period_ms:g}"
        try:
            same = float(period) == float(self.control_period_ms)
        except ValueError:
            return spec  # resolve() names the bad period
        if not same:
            given = str(self.control_period_ms)
            raise ConfigError(f"{option(name, repr(spec), spec)} is given at {period} ms per step, "
                              f"but {option('control_period_ms', given, given)} says another "
                              "period")
        return spec

    def _check_sensor_delays(self) -> None:
        """The sensor groups as strings (a millisecond delay with the control
        period), each parsed and the set checked (names, overlaps); what they
        do not combine with, refused."""
        specs = self.sensor_delays
        if isinstance(specs, str) or not isinstance(specs, (tuple, list)):
            raise ValueError(f"sensor_delays must be a sequence of NAME=START:STOP=DELAY specs, "
                             f"got {specs!r}")
        fixed = []
        for spec in specs:
            if not isinstance(spec, str):
                raise ValueError(f"sensor_delays: each group is a string NAME=START:STOP=DELAY, "
                                 f"got {spec!r}")
            parts = spec.strip().split("=", 2)
            if len(parts) == 3:
                parts[2] = self._with_period("sensor_delays", parts[2].strip())
            fixed.append("=".join(parts))
        object.__setattr__(self, "sensor_delays", tuple(fixed))
        groups = delays_lib.sensor_groups(self.sensor_delays)  # a ValueError names a bad one
        if not groups:
            return
        flag = option("sensor_delays", repr(self.sensor_delays[0]), self.sensor_delays[0])
        for name in ("obs_loss", "obs_delay_switch"):
            if getattr(self, name):
                value = str(getattr(self, name))
                raise ConfigError(f"{flag} does not combine with {option(name, value, value)}: "
                                  "the sensor groups' packets are neither lost nor switched")
        if self.learner.packet_ages:
            raise ConfigError(f"{flag} does not apply to dcac: its augmented state is built "
                              "from the observation channel's packet ages, which the sensor "
                              "groups' components do not share")

    def _check_vectorization(self) -> None:
        from dadac_envs import host

        if self.vectorization not in VECTORIZATIONS:
            raise ValueError(f"unknown vectorization {self.vectorization!r}; valid: "
                             f"{', '.join(VECTORIZATIONS)}")
        if self.vectorization != "sync" and not host.is_gym(self.env):
            flag = option("vectorization", repr(self.vectorization), self.vectorization)
            raise ConfigError(f"{flag} applies to Gymnasium envs (gym:<id>), which step on the "
                              f"host; env {self.env!r} steps inside the compiled program")

    def _check_dcac(self) -> None:
        """DCAC reads the delays from the packets: every total delay at least
        one step, the env's own delay (no assumed one), no drift, no loss."""
        if not self.learner.packet_ages:
            return
        try:
            dcac.check_total_delay(self.total_delay(), option("algo", "dcac", "dcac"))
        except ValueError as e:
            raise ConfigError(str(e)) from None
        for name in ("assumed_delay", "obs_delay_switch"):
            if getattr(self, name) is not None:
                raise ConfigError(f"{option(name)} does not apply to dcac: it reads each "
                                  "packet's delays, and its buffer is the env's largest total "
                                  "delay")
        for name in ("obs_loss", "action_loss"):
            if getattr(self, name):
                value = str(getattr(self, name))
                raise ConfigError(f"{option(name, value, value)} does not apply to dcac: "
                                  "with packet loss the held observation can be older than the "
                                  "largest delay, which its augmented state cannot hold")

    def _check_delay_estimation(self) -> None:
        """The estimator's settings, and the observation-delay switch."""
        delay_estimation.check_forgetting(self.delay_forgetting)
        delay_estimation.check_prior(self.delay_prior)
        if not self.learner.estimated_delay:
            for name, default in (("delay_forgetting", 1.0), ("delay_prior", 1.0)):
                value = getattr(self, name)
                if value != default:
                    raise ConfigError(f"{option(name, repr(value), str(value))} applies to "
                                      f"{option('delay_model', repr('estimated'), 'estimated')} "
                                      "only")
        if self.obs_delay_switch is not None:
            _, after = parse_delay_switch(self.obs_delay_switch)  # a ValueError naming a bad one
            markov = [d.name for d in (self.delays.obs, after)
                      if isinstance(d, delays_lib.MarkovDelay)]
            if markov:
                raise ConfigError(f"{option('obs_delay_switch')} switches between independent "
                                  f"delays; {markov[0]!r} is a Markov channel, whose link "
                                  "state already changes its delays")
        if self.assumed_delay is not None and self.learner.estimated_delay:
            raise ConfigError(f"{option('assumed_delay')} tells the learner a delay; "
                              f"{option('delay_model', repr('estimated'), 'estimated')} measures "
                              "it: choose one")

    @functools.cached_property
    def obs_switch(self):
        """``(env step, DelayDistribution)`` of ``obs_delay_switch``, or None
        (parsed once)."""
        return None if self.obs_delay_switch is None else parse_delay_switch(self.obs_delay_switch)

    def env_clock(self, step):
        """Each env's own step count (its clock, ``DelayWrapper``) after
        ``step`` env steps per seed: ``step // num_envs`` (``step`` may be
        traced)."""
        return step // self.num_envs

    def env_delay_switch(self):
        """``obs_delay_switch`` as each env counts it (``envs.make``'s
        ``obs_delay_switch``): the first clock whose env steps per seed reach
        ``STEP``, i.e. ``ceil(STEP / num_envs)``; None without a switch."""
        switch = self.obs_switch
        return None if switch is None else (-(-switch[0] // self.num_envs), switch[1])

    def _check_counters(self) -> None:
        """Every count must fit the int32 counters the compiled program keeps
        (env steps and updates, which overshoot ``total_steps`` by up to one
        chunk) and the seeds the uint32 PRNG seed range."""
        limit = INT32_MAX
        last_step = self.total_steps + self.steps_per_chunk
        if last_step > limit:
            raise ValueError(f"total_steps {self.total_steps} (+ a chunk of {self.steps_per_chunk}) "
                             f"does not fit the int32 step counter: at most {limit - self.steps_per_chunk}")
        if self.utd * last_step > limit:
            raise ValueError(f"total_steps {self.total_steps} x utd {self.utd:g} updates do not fit "
                             f"the int32 update counter (at most {limit})")
        for name in ("warmup_steps", "eval_every", "checkpoint_every", "chunk_steps",
                     "episode_length", "replay_size", "replay_capacity"):
            value = getattr(self, name)
            if value is not None and value > limit:
                raise ValueError(f"{name} {value} does not fit the int32 step counters (at most {limit})")
        if self.seed + self.seeds - 1 > 2**32 - 1:
            raise ValueError(f"seed {self.seed} (+ {self.seeds} seeds) is outside the PRNG seed "
                             f"range 0..{2**32 - 1}")

    def _check_iteration(self) -> None:
        """``utd * num_envs`` updates per vector step, or its reciprocal, is whole."""
        per_vstep = self.utd * self.num_envs
        if per_vstep >= 1 and abs(round(per_vstep) - per_vstep) > 1e-9:
            raise ValueError(f"utd * num_envs = {per_vstep:g} updates per vector step must be a "
                             "whole number (or its reciprocal a whole number)")
        if per_vstep < 1 and abs(round(1.0 / per_vstep) - 1.0 / per_vstep) > 1e-6:
            raise ValueError(f"1 / (utd * num_envs) = {1.0 / per_vstep:g} vector steps per update must "
                             "be a whole number")

    # -- derived, static ---------------------------------------------------
    @property
    def iteration(self) -> tuple[int, int]:
        """(env_repeats, updates_per_iter): vector steps and updates per iteration."""
        per_vstep = self.utd * self.num_envs
        if per_vstep >= 1:
            g = round(per_vstep)
            if abs(g - per_vstep) > 1e-9:
                raise ValueError(f"utd * num_envs = {per_vstep:g} updates per vector step must be a "
                                 "whole number (or its reciprocal a whole number)")
            return 1, int(g)
        m = round(1.0 / per_vstep)
        if abs(m - 1.0 / per_vstep) > 1e-6:
            raise ValueError(f"1 / (utd * num_envs) = {1.0 / per_vstep:g} vector steps per update must "
                             "be a whole number")
        return int(m), 1

    @property
    def steps_per_iter(self) -> int:
        return self.iteration[0] * self.num_envs

    @property
    def iters_per_chunk(self) -> int:
        return max(1, self.chunk_steps // self.steps_per_iter)

    @property
    def steps_per_chunk(self) -> int:
        return self.iters_per_chunk * self.steps_per_iter

    @property
    def replay_per_env(self) -> int:
        if self.replay_capacity is not None:
            return int(self.replay_capacity)
        return max(1, min(self.replay_size, self.total_steps) // self.num_envs)

    def make_env(self):
        """The delayed env of this config (``envs.make``, with the action
        history the learner reads)."""
        import dadac_envs as envs_lib

        kwargs = dict(self.env_kwargs)
        kwargs.setdefault("action_history", self.learner.action_history(self.learner_delay()))
        if self.learner.packet_ages:
            kwargs.setdefault("packet_ages", True)
        for name in ("obs_loss", "action_loss"):
            if getattr(self, name):
                kwargs.setdefault(name, getattr(self, name))
        if self.obs_switch is not None:
            kwargs.setdefault("obs_delay_switch", self.env_delay_switch())
        if self.sensor_delays:
            kwargs.setdefault("sensor_delays", self.sensor_delays)
            groups = delays_lib.sensor_groups(self.sensor_delays)
            try:  # the env's size from the registry (nothing is built)
                delays_lib.sensors.check_sensor_range(groups, envs_lib.describe(self.env).obs_size)
            except ValueError as e:
                raise ConfigError(f"env {self.env!r}: {e}") from None
        return envs_lib.make(self.env, obs_delay=self.obs_delay, action_delay=self.action_delay,
                             episode_length=self.episode_length, **kwargs)

    @functools.cached_property
    def delays(self) -> "Delays":
        """The observation, action and total delay distributions, resolved
        once (the config's fields keep the names or PMFs given)."""
        obs, action = delays_lib.resolve(self.obs_delay), delays_lib.resolve(self.action_delay)
        # the learner's total delay: a pair with a lost packet counts as the largest or later
        total = delays_lib.with_loss(delays_lib.convolve(obs, action), self.pair_loss)
        return Delays(obs, action, total)

    @property
    def pair_loss(self) -> float:
        """The probability that an observation-action pair has a lost packet:
        ``1 - (1 - obs_loss)(1 - action_loss)``."""
        return 1.0 - (1.0 - self.obs_loss) * (1.0 - self.action_loss)

    def total_delay(self) -> delays_lib.DelayDistribution:
        """``convolve(obs delay, action delay)``: the env's total delay."""
        return self.delays.total

    def learner_delay(self) -> delays_lib.DelayDistribution:
        """The total delay the learner is told: ``assumed_delay``, else the env's."""
        if self.assumed_delay is not None:
            return delays_lib.resolve(self.assumed_delay)
        return self.total_delay()

    def to_dict(self) -> dict:
        """The config as JSON-able data, with its ``"format"``: :data:`FORMAT_VERSION`."""
        d = {"format": FORMAT_VERSION, **dataclasses.asdict(self)}
        d["learner"] = dataclasses.asdict(self.learner)
        d["obs_delay"], d["action_delay"] = self.delays.obs.to_dict(), self.delays.action.to_dict()
        if self.assumed_delay is not None:
            d["assumed_delay"] = delays_lib.resolve(self.assumed_delay).to_dict()
        d["env_kwargs"] = {k: v for k, v in self.env_kwargs}
        del d["replay_capacity"]  # the derived size below says it, pinned or not
        d["replay_capacity_per_env"] = self.replay_per_env  # a resumed run must match it
        return d


def parse_delay_switch(spec) -> tuple[int, delays_lib.DelayDistribution]:
    """``"STEP:DELAY"`` -> ``(STEP, the delay)``: the observation delay in force
    from env step ``STEP`` (per seed) on. A ValueError names a bad one."""
    text = spec if isinstance(spec, str) else None
    step, sep, delay = (text or "").partition(":")
    if not sep or not delay.strip():
        raise ValueError(f"obs_delay_switch must be STEP:DELAY (e.g. 20000:double_gaussian), "
                         f"got {spec!r}")
    try:
        step = int(step)
    except ValueError:
        raise ValueError(f"obs_delay_switch {spec!r}: the step {step!r} is not an integer") from None
    if step < 0:
        raise ValueError(f"obs_delay_switch {spec!r}: the step must be >= 0, got {step}")
    try:
        return step, delays_lib.resolve(delay.strip())
    except ValueError as e:
        raise ValueError(f"obs_delay_switch {spec!r}: {e}") from None
