"""Configuration: what to train, with which learner, and how runs relate.

* :class:`LearnerConfig` (the learner: algorithm, networks, hyperparameters)
  and :class:`TrainConfig` (env, delays, budget, schedules, seeds; it holds a
  ``LearnerConfig``). Both are frozen dataclasses, validated when made;
  shape fields are static, the traced hyperparameters are derived from the
  fields named by :class:`Hyperparams`.
* The named configurations (``paper``, ``official``, ``fast``): :data:`PRESETS`,
  :func:`make`.
* How saved configs relate to this version: ``TrainConfig.to_dict`` /
  :func:`config_from_dict` (a run's ``config.json``), :data:`ADDED_FIELDS`
  (what a config saved before a field existed means), :data:`RESUMABLE_FIELDS`
  and :func:`config_differences` (which fields a resumed run may change).

Presets:

* ``paper``: the paper's hyperparameter table (1 update per env step for
  1e6 env steps, uniform-random warm-up, alpha0 = 0.2, ...).
* ``official``: the choices of the authors' PyTorch code that made the
  paper's curves, where the text leaves them open: 20 envs stepped together
  and one update per iteration (1 update per 20 env steps) for 1e6 updates,
  the ``one`` discount, alpha0 = e, actor log-std <= 0.5, a Polyak-averaged
  target policy, the exact GELU, warm-up under the initial policy,
  evaluation every 2,500 iterations (50,000 env steps) over 10 episodes.
  The critic stays this project's (DSAC-T's twin Gaussian critic and loss);
  the authors' single critic with a fixed TD bound is not implemented.
* ``fast``: small nets and budget, for the cheap env and quick checks.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from typing import Any, NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from dadac_jax import algorithms
from dadac_jax import delays as delays_lib
from dadac_jax import targets
from dadac_jax.errors import ConfigError, option
from dadac_jax.networks import ACTIVATIONS, MATMUL_DTYPES, dense_dot_general, get_activation
from dadac_jax.validation import check_int, check_number

__all__ = [
    "LearnerConfig", "Hyperparams", "TrainConfig", "Delays", "WARMUP_ACTIONS", "DELAY_MODELS",
    "LAYOUTS", "INT32_MAX", "parse_delay_switch",
    "PRESETS", "make", "algos", "config_from_dict",
    "ADDED_FIELDS", "RESUMABLE_FIELDS", "config_differences", "CliOption", "cli_options",
]


#: The largest value the trainer's int32 step and update counters hold.
INT32_MAX = 2**31 - 1
#: ``TrainConfig.warmup_actions`` values: uniform random actions, or the initial policy.
WARMUP_ACTIONS = ("uniform", "policy")
#: ``LearnerConfig.delay_model`` values: the env's delay PMF, or one measured online.
DELAY_MODELS = ("known", "estimated")
#: ``TrainConfig.layout`` values: how a run splits over devices (:mod:`dadac_jax.layout`).
LAYOUTS = ("auto", "env", "seed")


def _option(default, help: str, *, cli_name: Optional[str] = None, choices=None, kind: str = "",
            none_means: Optional[str] = None, cli: bool = True, factory: bool = False):
    """A config field with what a command line needs to offer it: ``help``,
    its option name ``cli_name`` (default: the field's name with dashes),
    ``choices``, a ``kind`` of
    value beyond its type (``"delay"``: a delay spec, ``none`` for None),
    what None means (``none_means``), or ``cli=False`` for a field no flag
    sets. ``experiments.run`` builds its flags from these (:func:`cli_options`)."""
    metadata = {"help": help, "cli_name": cli_name, "choices": choices, "kind": kind,
                "none_means": none_means, "cli": cli}
    if factory:
        return dataclasses.field(default_factory=default, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


class CliOption(NamedTuple):
    """A config field offered on the command line (:func:`cli_options`)."""

    path: str           # "total_steps", "learner.batch_size"
    name: str           # the option's name on a command line: "steps", "batch-size"
    type: Any           # the field's type (int, float, str, bool, Optional[int], Tuple[int, ...])
    help: str
    choices: Any
    kind: str
    none_means: Optional[str]


def cli_options() -> list[CliOption]:
    """Every field of :class:`TrainConfig` and its :class:`LearnerConfig`
    that a flag sets, in field order: a new field is a new flag."""
    import typing

    out = []
    for cls, prefix in ((TrainConfig, ""), (LearnerConfig, "learner.")):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            m = f.metadata
            if not m or not m.get("cli", True):
                continue
            name = m.get("cli_name") or f.name.replace("_", "-")
            out.append(CliOption(prefix + f.name, name, hints[f.name], m["help"], m.get("choices"),
                                 m.get("kind", ""), m.get("none_means")))
    return out


class Hyperparams(NamedTuple):
    """Traced hyperparameters (float32 scalars in ``LearnerState.hparams``):
    each is the :class:`LearnerConfig` field of its name
    (:meth:`LearnerConfig.hyperparams`)."""

    critic_lr: jax.Array
    actor_lr: jax.Array
    alpha_lr: jax.Array
    gamma: jax.Array
    tau: jax.Array
    tau_b: jax.Array
    target_entropy: jax.Array


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """Learner configuration (defaults: the paper's hyperparameter table).

    Static (fix shapes and code paths): ``algo``, ``hidden_sizes``,
    ``activation`` (``"gelu"``: tanh approximation; ``"gelu_exact"``: the
    authors' code's), ``batch_size`` (for the caller's sampler; the update
    accepts any batch size), ``policy_delay``, ``discount_mode``,
    ``dsac_eps``, ``clip_scale``, ``min_std``, ``adam_eps``, ``bpql_delay``
    (BPQL's assumed constant delay; None: the rounded mean of the total
    delay), ``log_std_min`` / ``log_std_max`` (the actor's log-std clip;
    the authors' code clips to ``[-20, 0.5]``), ``target_policy`` and
    ``target_policy_tau``:

    * ``target_policy=False`` (default): the next actions of the target,
      ``a'_k ~ pi(.|s'_k)``, come from the online actor (SAC, DSAC-T's
      paper);
    * ``target_policy=True``: from a Polyak-averaged copy of the actor
      (``LearnerState.target_actor``, as the authors' code and the DSAC-T
      code do), updated with the target critic after each actor step:
      ``phi' <- (1 - tau_pi) phi' + tau_pi phi`` with ``tau_pi =
      target_policy_tau`` (None: ``tau``).

    Cheaper estimators of the value-corrected target (dadac, sac_vc only;
    static, one at a time; :mod:`dadac_jax.learner` states the maths):

    * ``offset_samples=M``: each window draws ``M`` offsets from its offset
      weights and the target networks run on those only (None: every offset,
      the exact correction);
    * ``segment_length=L``: the batch is ``batch_size / L`` segments of ``L``
      consecutive windows of one env row, and the target networks run once
      per position of a segment, shared by the windows that hold it (1: one
      window per sample).

    Where the target's delay PMF comes from (static): ``delay_model="known"``
    (the total-delay distribution given to ``make_learner``, a constant of
    the program) or ``"estimated"``: a window of ``max_delay + 1`` offsets
    and a PMF that is traced data, ``LearnerState.pmf``, which the caller
    replaces (the trainer, from :mod:`dadac_jax.delay_estimation`, every
    iteration) without recompiling.

    Traced (copied into ``LearnerState.hparams`` by ``init``): ``critic_lr``,
    ``actor_lr``, ``alpha_lr``, ``gamma``, ``tau``, ``tau_b``,
    ``target_entropy`` (None: ``-action_size``). ``init_alpha`` sets the
    initial temperature (the authors' code: ``e``, log alpha = 1).
    """

    algo: str = _option("dadac", "the algorithm (dadac_jax.algorithms)", cli=False)
    hidden_sizes: Tuple[int, ...] = _option((256, 256, 256), "hidden layer sizes, comma separated",
                                          cli_name="hidden")
    activation: str = _option("gelu", "hidden activation; gelu is the tanh approximation, "
                              "gelu_exact the exact GELU", choices=tuple(sorted(ACTIVATIONS)))
    critic_lr: float = _option(1e-4, "critic learning rate")
    actor_lr: float = _option(1e-4, "actor learning rate")
    alpha_lr: float = _option(3e-4, "temperature learning rate")
    init_alpha: float = _option(0.2, "initial temperature")
    target_entropy: Optional[float] = _option(None, "entropy target of the temperature",
                                               none_means="-(action size)")
    gamma: float = _option(0.99, "discount")
    tau: float = _option(0.005, "Polyak rate of the target critic")
    tau_b: float = _option(0.005, "rate of DSAC-T's running b and omega")
    batch_size: int = _option(256, "samples per update")
    policy_delay: int = _option(2, "critic updates per actor, temperature and target update")
    discount_mode: str = _option(
        targets.DEFAULT_DISCOUNT_MODE, "discount of offset k: gamma (one: the authors' code; 3.5x "
        "the final return of offset on hopper) or gamma^max(k,1) (offset: the equations as printed)",
        choices=targets.DISCOUNT_MODES)
    dsac_eps: float = _option(0.1, "DSAC-T's epsilon in its gradient scale")
    clip_scale: float = _option(3.0, "DSAC-T's clip of the sampled target, in units of b")
    min_std: float = _option(1e-3, "smallest standard deviation of a critic head")
    adam_eps: float = _option(1e-8, "Adam's epsilon")
    bpql_delay: Optional[int] = _option(None, "BPQL's assumed constant delay",
                                         none_means="the rounded mean of the total delay")
    matmul_dtype: str = _option(
        "float32", "dense-layer matmul operands: float32, or bfloat16 with float32 accumulation "
        "(faster on CPUs with AMX / AVX-512 BF16)", choices=MATMUL_DTYPES)
    log_std_min: float = _option(-20.0, "lower clip of the actor's log-std")
    log_std_max: float = _option(2.0, "upper clip of the actor's log-std")
    target_policy: bool = _option(False, "draw the target's next actions from a Polyak-averaged "
                                                 "actor")
    target_policy_tau: Optional[float] = _option(None, "Polyak rate of the target actor",
                                                  none_means="tau")
    offset_samples: Optional[int] = _option(
        None, "value correction (dadac, sac_vc) on M offsets drawn per window from its offset "
        "weights instead of on every offset: an unbiased estimate of the exact update at about "
        "SAC's cost", none_means="every offset (exact)")
    segment_length: int = _option(
        1, "value correction (dadac, sac_vc) on segments of L consecutive windows of one env "
        "row: the target networks run once per position (L + K rows, not L (K + 1)); the batch "
        "size must be a multiple of L")
    delay_model: str = _option(
        "known", "where the value correction's delay PMF comes from: the env's distribution "
        "(known), or measured from the packets' delays while training (estimated, with a max "
        "delay)", choices=DELAY_MODELS)
    max_delay: Optional[int] = _option(
        None, "with an estimated delay model: the largest total delay the window holds (K; "
        "longer delays count as K)", none_means="the known distribution's")

    def __post_init__(self):
        algorithms.get(self.algo)  # a ValueError naming the valid ones
        try:
            hidden = tuple(self.hidden_sizes)
        except TypeError as e:
            raise ValueError(f"hidden_sizes must be a sequence of positive integers, "
                             f"got {self.hidden_sizes!r}") from e
        try:
            if not hidden:
                raise ValueError("empty")
            hidden = tuple(check_int("a layer size", h) for h in hidden)
        except ValueError:
            raise ValueError(f"hidden_sizes must be a non-empty sequence of positive integers, "
                             f"got {self.hidden_sizes!r}") from None
        object.__setattr__(self, "hidden_sizes", hidden)
        get_activation(self.activation)
        for name in ("critic_lr", "actor_lr", "alpha_lr", "init_alpha", "dsac_eps",
                     "clip_scale", "min_std", "adam_eps"):
            check_number(name, getattr(self, name), low=0.0)
        for name in ("gamma", "tau", "tau_b"):
            check_number(name, getattr(self, name), low=0.0, high=1.0)
        check_number("target_entropy", self.target_entropy, allow_none=True)
        for name in ("batch_size", "policy_delay"):
            check_int(name, getattr(self, name))
        targets.check_discount_mode(self.discount_mode)
        dense_dot_general(self.matmul_dtype)  # validates
        for name in ("log_std_min", "log_std_max"):
            check_number(name, getattr(self, name))
        if not self.log_std_min < self.log_std_max:
            raise ValueError(f"log_std_min ({self.log_std_min!r}) must be below log_std_max "
                             f"({self.log_std_max!r})")
        if not isinstance(self.target_policy, (bool, np.bool_)):
            raise ValueError(f"target_policy must be True or False, got {self.target_policy!r}")
        check_number("target_policy_tau", self.target_policy_tau, low=0.0, high=1.0,
                     allow_none=True)
        if self.target_policy_tau is not None and not self.target_policy:
            raise ValueError(f"target_policy_tau={self.target_policy_tau!r} is given but "
                             "target_policy is False")
        check_int("bpql_delay", self.bpql_delay, minimum=0, allow_none=True)
        self._check_estimators()
        self._check_delay_model()

    def _check_delay_model(self) -> None:
        """``delay_model`` and ``max_delay``: an estimated PMF needs a window
        size and a target that mixes offsets."""
        if self.delay_model not in DELAY_MODELS:
            raise ValueError(f"unknown delay_model {self.delay_model!r}; valid: "
                             f"{', '.join(DELAY_MODELS)}")
        check_int("max_delay", self.max_delay, minimum=0, allow_none=True)
        if self.max_delay is not None and self.max_delay > delays_lib.MAX_DELAY:
            raise ValueError(f"max_delay {self.max_delay} is above the largest delay supported, "
                             f"{delays_lib.MAX_DELAY}")
        model = option("delay_model", repr(self.delay_model), self.delay_model)
        if self.delay_model == "estimated":
            if self.max_delay is None:
                raise ConfigError(f"{model} needs {option('max_delay')}: the largest total delay "
                                  "its window holds")
            if not self.value_correction:
                raise ConfigError(f"{model} applies to the value-corrected target only (dadac, "
                                  f"sac_vc); {self.algo} does not use a delay PMF")
        elif self.max_delay is not None:
            raise ConfigError(f"{option('max_delay', str(self.max_delay), str(self.max_delay))} "
                              f"applies to {option('delay_model', repr('estimated'), 'estimated')}"
                              " only (a known delay sets its own window)")

    @property
    def estimated_delay(self) -> bool:
        """The offset PMF is measured while training (traced, in the learner state)."""
        return self.delay_model == "estimated"

    def _check_estimators(self) -> None:
        """``offset_samples`` and ``segment_length``: cheaper estimates of the
        value-corrected target, so only for algorithms that have one."""
        check_int("offset_samples", self.offset_samples, allow_none=True)
        check_int("segment_length", self.segment_length)
        sampled, segmented = self.offset_samples is not None, self.segment_length != 1
        given = lambda name: option(name, str(getattr(self, name)), str(getattr(self, name)))  # noqa: E731
        if (sampled or segmented) and not self.value_correction:
            raise ConfigError(f"{given('offset_samples' if sampled else 'segment_length')} "
                              f"applies to the value-corrected target only (dadac, sac_vc); "
                              f"{self.algo} has a one-step target")
        if sampled and segmented:
            raise ConfigError(f"{given('offset_samples')} and {given('segment_length')} are two "
                              "estimators of the same target: choose one")
        if self.batch_size % self.segment_length:
            raise ConfigError(f"{option('batch_size')} {self.batch_size} is not a multiple of "
                              f"{option('segment_length')} {self.segment_length}")

    def action_history(self, delay: delays_lib.DelayLike) -> int:
        """How many past actions the actor's input holds for the total ``delay``
        (``K`` for state_aug_mlp, BPQL's ``d``, else 0): the env's ``action_history``."""
        delay = delays_lib.resolve(delay)
        return self.algorithm.history(delay.max_delay, delay.mean, self.bpql_delay)

    @property
    def algorithm(self) -> algorithms.Algorithm:
        """The row of :mod:`dadac_jax.algorithms` for ``algo``."""
        return algorithms.ALGORITHMS[self.algo]

    @property
    def distributional(self) -> bool:
        """Gaussian twin critic with the DSAC-T loss (dadac, dsac)."""
        return self.algorithm.distributional

    @property
    def value_correction(self) -> bool:
        """Targets mix offsets with the total-delay PMF (dadac, sac_vc)."""
        return self.algorithm.value_correction

    def hyperparams(self, action_size: int) -> Hyperparams:
        """The traced hyperparameters, as float32 scalars: the fields named
        by :class:`Hyperparams` (``target_entropy`` None: ``-action_size``)."""
        values = {name: getattr(self, name) for name in Hyperparams._fields}
        if values["target_entropy"] is None:
            values["target_entropy"] = -float(action_size)
        return Hyperparams(**{k: jnp.asarray(v, jnp.float32) for k, v in values.items()})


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
        :mod:`dadac_jax.delay_estimation`).
      obs_delay_switch: ``"STEP:DELAY"``: the env's observation delay becomes
        ``DELAY`` from env step ``STEP`` (per seed) on, inside the compiled
        program; None: no switch.
      layout: how the run splits over devices (all of every process's under
        ``jax.distributed``): ``"env"`` splits env and replay rows over them
        (``num_envs`` a multiple of the device count; the learner replicated,
        its gradients all-reduced), ``"seed"`` whole seeds per device
        (``seeds`` a multiple; no gradient traffic), ``"auto"`` env where
        ``num_envs`` divides over the devices, else seed, else (one process
        only) the largest device count that divides (:mod:`dadac_jax.layout`).
      learner: the learner's config (algorithm, nets, hyperparameters).
      env_kwargs: extra keyword arguments for ``envs.make`` as (key, value) pairs.
    """

    env: str = _option("humanoid", "a registered env name", cli=False)
    obs_delay: Any = _option("double_gaussian", "observation delay: "
                             + ", ".join(delays_lib.names()), kind="delay")
    action_delay: Any = _option(None, "action delay, the same forms", kind="delay", none_means="none")
    episode_length: Optional[int] = _option(None, "time limit in env steps",
                                           none_means="the env's own")
    num_envs: int = _option(1, "envs stepped together")
    total_steps: int = _option(1_000_000, "env steps per seed", cli_name="steps")
    utd: float = _option(1.0, "gradient updates per env step")
    warmup_steps: int = _option(10_000, "env steps before learning", cli_name="warmup")
    warmup_actions: str = _option("uniform", "warm-up actions: uniform in [-1, 1], or the initial "
                                  "policy's", choices=WARMUP_ACTIONS)
    replay_size: int = _option(1_000_000, "replay capacity per seed (at most the env steps)")
    replay_capacity: Optional[int] = _option(None, "replay slots per env, when pinned", cli=False)
    chunk_steps: int = _option(1_000, "env steps per compiled chunk")
    eval_every: int = _option(10_000, "env steps between evaluations (0: none)")
    eval_episodes: int = _option(10, "episodes per evaluation")
    checkpoint_every: int = _option(50_000, "env steps between checkpoints (0: at the end only)")
    seeds: int = _option(1, "independent seeds trained in one program (vmapped)")
    seed: int = _option(0, "first seed; the seeds are seed .. seed + seeds - 1")
    assumed_delay: Any = _option(
        None, "the total-delay distribution the learner is told, when it is not the env's "
        "(a misspecified delay; the same forms as the observation delay)", kind="delay",
        none_means="the env's true total delay")
    delay_forgetting: float = _option(
        1.0, "with an estimated delay model: each env step weighs the delay counts seen so far by "
        "F (1: keep all; below 1 the estimate follows a drifting delay, memory about 1/(1-F) "
        "env steps)")
    delay_prior: float = _option(1.0, "with an estimated delay model: the Dirichlet prior count "
                                 "of every delay 0..K")
    obs_delay_switch: Optional[str] = _option(
        None, "STEP:DELAY: the observation delay becomes DELAY at env step STEP (a drifting "
        "delay; the learner is not told)", none_means="no switch")
    layout: str = _option(
        "auto", "how the run splits over devices: env (env and replay rows over every device, "
        "learner replicated, gradients all-reduced), seed (whole seeds per device, no gradient "
        "traffic), auto (env if num_envs divides over the devices, else seed)", choices=LAYOUTS)
    learner: LearnerConfig = _option(LearnerConfig, "the learner", cli=False, factory=True)
    env_kwargs: tuple = _option((), "extra envs.make arguments", cli=False)

    def __post_init__(self):
        import envs as envs_lib  # the registry's names (the env itself is built by make_env)

        if not isinstance(self.env, str) or self.env not in envs_lib.names():
            raise ValueError(f"unknown env {self.env!r}; valid: {', '.join(envs_lib.names())}")
        for name in ("obs_delay", "action_delay", "assumed_delay"):
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
            delays_lib.resolve(getattr(self, name))  # raises on a bad name or PMF
        for name in ("num_envs", "total_steps", "replay_size", "chunk_steps", "seeds",
                     "eval_episodes"):
            check_int(name, getattr(self, name))
        for name in ("warmup_steps", "eval_every", "checkpoint_every", "seed"):
            check_int(name, getattr(self, name), minimum=0)
        for name in ("replay_capacity", "episode_length"):
            check_int(name, getattr(self, name), allow_none=True)
        check_number("utd", self.utd, low=0.0)
        self.iteration  # validates the utd / num_envs combination
        self._check_counters()
        try:
            self.total_delay()
        except ValueError as e:
            raise ValueError(f"total delay (obs_delay + action_delay): {e}") from None
        self._check_delay_estimation()
        if self.layout not in LAYOUTS:
            raise ValueError(f"unknown layout {self.layout!r}; valid: {', '.join(LAYOUTS)}")
        if self.warmup_actions not in WARMUP_ACTIONS:
            raise ValueError(f"unknown warmup_actions {self.warmup_actions!r}; valid: "
                             f"{', '.join(WARMUP_ACTIONS)}")
        if self.replay_per_env < 2:
            raise ValueError(f"replay_size {self.replay_size} leaves under 2 transitions per env "
                             f"with num_envs={self.num_envs}")

    def _check_delay_estimation(self) -> None:
        """The estimator's settings, and the observation-delay switch."""
        from dadac_jax import delay_estimation

        delay_estimation.check_forgetting(self.delay_forgetting)
        delay_estimation.check_prior(self.delay_prior)
        if not self.learner.estimated_delay:
            for name, default in (("delay_forgetting", 1.0), ("delay_prior", 1.0)):
                value = getattr(self, name)
                if value != default:
                    raise ConfigError(f"{option(name, repr(value), str(value))} applies to "
                                      f"{option('delay_model', repr('estimated'), 'estimated')} "
                                      "only")
        self.obs_switch  # parses (and checks) obs_delay_switch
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
        import envs as envs_lib

        kwargs = dict(self.env_kwargs)
        kwargs.setdefault("action_history", self.learner.action_history(self.learner_delay()))
        if self.obs_switch is not None:
            kwargs.setdefault("obs_delay_switch", self.env_delay_switch())
        return envs_lib.make(self.env, obs_delay=self.obs_delay, action_delay=self.action_delay,
                             episode_length=self.episode_length, **kwargs)

    @functools.cached_property
    def delays(self) -> "Delays":
        """The observation, action and total delay distributions, resolved
        once (the config's fields keep the names or PMFs given)."""
        obs, action = delays_lib.resolve(self.obs_delay), delays_lib.resolve(self.action_delay)
        return Delays(obs, action, delays_lib.convolve(obs, action))

    def total_delay(self) -> delays_lib.DelayDistribution:
        """``convolve(obs delay, action delay)``: the env's total delay."""
        return self.delays.total

    def learner_delay(self) -> delays_lib.DelayDistribution:
        """The total delay the learner is told: ``assumed_delay``, else the env's."""
        if self.assumed_delay is not None:
            return delays_lib.resolve(self.assumed_delay)
        return self.total_delay()

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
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


def _paper(env: str, algo: str) -> TrainConfig:
    return TrainConfig(env=env, learner=LearnerConfig(algo=algo))


def _official(env: str, algo: str) -> TrainConfig:
    learner = LearnerConfig(algo=algo, discount_mode="one", init_alpha=math.e, log_std_max=0.5,
                            target_policy=True, activation="gelu_exact")
    return TrainConfig(env=env, learner=learner, num_envs=20, utd=1 / 20,
                       total_steps=20_000_000, warmup_steps=10_000, warmup_actions="policy",
                       replay_size=1_000_000, chunk_steps=2_000, eval_every=50_000,
                       eval_episodes=10, checkpoint_every=1_000_000)


def _fast(env: str, algo: str) -> TrainConfig:
    learner = LearnerConfig(algo=algo, hidden_sizes=(64, 64), batch_size=64,
                            critic_lr=1e-3, actor_lr=1e-3, alpha_lr=1e-3)
    return TrainConfig(env=env, learner=learner, total_steps=20_000, warmup_steps=1_000,
                       replay_size=100_000, num_envs=1, chunk_steps=250, eval_every=2_000,
                       eval_episodes=5, checkpoint_every=5_000)


PRESETS = {"paper": _paper, "official": _official, "fast": _fast}


def algos() -> tuple[str, ...]:
    return tuple(algorithms.ALGOS)


def make(preset: str, env: str = "humanoid", algo: str = "dadac") -> TrainConfig:
    """The config of ``preset`` for ``env`` and ``algo``."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid: {', '.join(sorted(PRESETS))}")
    if algo not in algorithms.ALGOS:
        raise ValueError(f"unknown algo {algo!r}; valid: {', '.join(algorithms.ALGOS)}")
    return PRESETS[preset](env, algo)


def _delay_spec(d):
    """Back from ``DelayDistribution.to_dict()``: the name when it resolves
    to the same PMF, else the PMF itself."""
    if d is None or isinstance(d, str):
        return d
    dist = delays_lib.DelayDistribution.from_dict(d)
    try:
        named = delays_lib.get(d.get("name", ""))
        if named == dist:
            return d["name"]
    except (ValueError, TypeError):
        pass
    return tuple(float(x) for x in d["pmf"])


def config_from_dict(d: dict) -> TrainConfig:
    """Inverse of ``TrainConfig.to_dict`` (reads a run's config.json)."""
    d = dict(d)
    learner = dict(d.pop("learner"))
    for key, old in ADDED_FIELDS.items():  # what a config saved without the field means
        part, _, name = key.rpartition(".")
        (learner if part == "learner" else d).setdefault(name, old)
    for k, v in list(learner.items()):
        if isinstance(v, list):
            learner[k] = tuple(v)
    capacity = d.pop("replay_capacity_per_env", None)
    if capacity is not None:  # the replay of a saved run cannot be resized: pin it
        d["replay_capacity"] = int(capacity)
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = set(d) - fields
    if unknown:
        raise ValueError(f"config has unknown fields {sorted(unknown)}")
    d["obs_delay"] = _delay_spec(d.get("obs_delay"))
    d["action_delay"] = _delay_spec(d.get("action_delay"))
    d["assumed_delay"] = _delay_spec(d.get("assumed_delay"))
    d["env_kwargs"] = tuple(sorted((d.get("env_kwargs") or {}).items()))
    return TrainConfig(learner=LearnerConfig(**learner), **d)


#: Config fields a resumed run may change: budgets and host-side schedules.
#: (``replay_size`` and ``replay_capacity`` are compared through the derived
#: ``replay_capacity_per_env``, the size the saved replay actually has.)
RESUMABLE_FIELDS = frozenset({"total_steps", "eval_every", "eval_episodes", "checkpoint_every",
                              "chunk_steps", "replay_size", "replay_capacity"})

#: Config fields added after checkpoints were first written, or whose default
#: changed since, with the value a config without the field means: the
#: behaviour the run was trained with (an older run resumes unchanged).
ADDED_FIELDS = {"learner.matmul_dtype": "float32", "learner.log_std_min": -20.0,
                "learner.log_std_max": 2.0, "learner.target_policy": False,
                "learner.target_policy_tau": None, "warmup_actions": "uniform",
                "learner.discount_mode": "offset", "learner.offset_samples": None,
                "learner.segment_length": 1, "learner.delay_model": "known",
                "learner.max_delay": None, "delay_forgetting": 1.0, "delay_prior": 1.0,
                "obs_delay_switch": None, "assumed_delay": None, "layout": "auto"}

def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and k not in ("obs_delay", "action_delay", "assumed_delay"):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(saved: dict, current: dict) -> list[tuple[str, Any, Any]]:
    """``(field, saved value, current value)`` for each field (dotted, e.g.
    ``learner.discount_mode``) in which a run of ``current`` cannot continue
    one of ``saved``: every field but :data:`RESUMABLE_FIELDS`, a field
    missing from either read as its :data:`ADDED_FIELDS` value."""
    normal = lambda d: json.loads(json.dumps(d, default=str))  # noqa: E731  (tuples -> lists)
    a, b = _flatten(normal(saved)), _flatten(normal(current))
    a, b = {**ADDED_FIELDS, **a}, {**ADDED_FIELDS, **b}
    return [(key, a.get(key, "<missing>"), b.get(key, "<missing>"))
            for key in sorted(set(a) | set(b))
            if key.split(".")[0] not in RESUMABLE_FIELDS
            and a.get(key, "<missing>") != b.get(key, "<missing>")]


