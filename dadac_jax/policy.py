"""A trained policy, loaded from a run directory.

    policy = dadac_jax.load_policy("runs/pendulum-dadac")
    env = policy.make_env()                       # the delays it was trained with
    state = env.reset(jax.random.PRNGKey(0))
    action = policy(state)                        # deterministic by default

``load_policy`` reads the run's newest intact checkpoint (or the one of a
given ``step``), verified against its checksums, and only the learner's part
of it: a run's replay is not read. The policy acts on a delayed env state
(unbatched, or batched over leading axes), so a baseline that acts on the
last actions sent reads them from ``state.info['action_history']``; make
its env with :meth:`Policy.make_env`, which keeps the history the policy was
trained with whatever delays it is evaluated under.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, NamedTuple, Optional

import jax

from dadac_jax.runfiles import checkpoint as ckpt_lib
from dadac_jax.training import evaluation, host_loop
from dadac_jax.config import Delays
from dadac_jax.core.errors import CheckpointError, ConfigError

__all__ = ["Policy", "TrainedDelays", "LoadedRun", "AS_TRAINED", "load_policy", "load_run", "make_env"]

#: ``Policy.make_env``'s default: the delay the policy was trained with.
AS_TRAINED = "as trained"


#: The delays a policy was trained under: ``obs``, ``action`` and ``total``.
TrainedDelays = Delays


class LoadedRun(NamedTuple):
    """A checkpoint's learner state with what it takes to use it.

    ``config`` is the run's :class:`~dadac_jax.training.trainer.TrainConfig` (the one
    the checkpoint records), ``learner`` its :class:`~dadac_jax.agent.learner.Learner`,
    ``learner_states`` every seed's learner state (leading axis = seed) and
    ``step`` the env step the checkpoint was written at.
    """

    run_dir: str
    config: Any
    learner: Any
    learner_states: Any
    step: int


@dataclasses.dataclass(frozen=True, eq=False)  # hashed by identity: jax.jit(policy)
class Policy:
    """Seed ``seed`` of a trained run, acting on delayed env states.

    ``policy(state, key=None) -> action`` (``state`` from an env of
    :meth:`make_env`; batched states give batched actions; ``key`` only
    matters when not ``deterministic``). Pure in ``state`` and ``key``:
    ``jax.jit(policy)`` works. ``params`` are the actor's; ``config``,
    ``env_name`` and ``delay`` say what it was trained on, ``step`` after how
    many env steps, ``seed`` which seed of the run (PRNG seed
    ``config.seed + seed``).
    """

    config: Any
    seed: int
    step: int
    params: Any
    learner: Any = dataclasses.field(repr=False)
    deterministic: bool = True

    @property
    def env_name(self) -> str:
        return self.config.env

    @property
    def delay(self) -> TrainedDelays:
        return self.config.delays

    def __call__(self, state, key: Optional[jax.Array] = None) -> jax.Array:
        return evaluation.act_on_state(self.learner, self.params, state, key, self.deterministic)

    def act(self, obs, info=None, key: Optional[jax.Array] = None) -> jax.Array:
        """The action for an observation ``obs`` and its env ``info`` (a
        Gymnasium env's ``(obs, info)`` from :meth:`make_env`, whose
        ``action_history`` a baseline reads), unbatched or batched."""
        return evaluation.act_on_obs(self.learner, self.params, jax.numpy.asarray(obs), info, key,
                                     self.deterministic, missing_history="use the env of "
                                     "Policy.make_env, which keeps them")

    def make_env(self, obs_delay=AS_TRAINED, action_delay=AS_TRAINED, **kwargs):
        """The delayed env the policy was trained on, or the same under other
        delays: :func:`make_env` for this policy's run."""
        return make_env(self.config, self.learner, obs_delay, action_delay, **kwargs)


def make_env(config, learner, obs_delay=AS_TRAINED, action_delay=AS_TRAINED, **kwargs):
    """The delayed env (``envs.make``; for a Gymnasium run, one Gymnasium env
    delayed on the host, :func:`dadac_envs.host.delayed_env`, to step with
    :meth:`Policy.act`) a run of ``config`` trained on, under
    other delays when given (anything ``dadac_jax.core.delays.resolve`` accepts;
    None = no delay). The episode length, the env options and the action
    history ``learner`` acts on, the sensor groups' delays, stay the trained ones (a State Augmentation
    policy keeps reading its K actions under a longer delay), and so does an
    observation-delay switch under the trained observation delay (start the
    env's clock at a training step with ``env.with_clock``); ``kwargs``
    override ``envs.make`` arguments."""
    import dadac_envs as envs_lib

    if host_loop.is_host_env(config.env):  # one delayed Gymnasium env, on the host
        from dadac_envs import host

        return host.delayed_env(host_loop.maker(config), config.obs_delay if obs_delay is AS_TRAINED
                                else obs_delay, config.action_delay if action_delay is AS_TRAINED
                                else action_delay, action_history=learner.action_history,
                                packet_ages=learner.packet_ages, obs_loss=config.obs_loss,
                                action_loss=config.action_loss,
                                sensor_delays=config.sensor_delays)
    args = dict(config.env_kwargs)
    args.update(episode_length=config.episode_length, action_history=learner.action_history)
    if learner.packet_ages:
        args["packet_ages"] = True
    for name in ("obs_loss", "action_loss"):  # the link's losses, as trained
        if getattr(config, name):
            args[name] = getattr(config, name)
    if config.sensor_delays:  # the sensors' delays, as trained
        args["sensor_delays"] = config.sensor_delays
    if obs_delay is AS_TRAINED and config.obs_switch is not None:  # the drift it trained under
        args["obs_delay_switch"] = config.env_delay_switch()
    args.update(kwargs)
    return envs_lib.make(
        config.env,
        obs_delay=config.obs_delay if obs_delay is AS_TRAINED else obs_delay,
        action_delay=config.action_delay if action_delay is AS_TRAINED else action_delay,
        **args)


def _checkpoint(ckpt_dir: Path, step: Optional[int]) -> tuple[int, dict]:
    if step is None:
        return ckpt_lib.newest_intact(ckpt_dir)
    steps = ckpt_lib.list_steps(ckpt_dir)
    if int(step) not in steps:
        raise CheckpointError(f"no checkpoint of step {step} in {ckpt_dir}; it has "
                              f"{', '.join(map(str, steps)) or 'none'}")
    try:
        return int(step), ckpt_lib.verify(ckpt_dir, int(step))
    except ckpt_lib.DamagedCheckpoint as e:
        raise CheckpointError(f"checkpoint {ckpt_dir}/step_{step} is damaged: {e}") from None


def load_run(run_dir: str | os.PathLike, step: Optional[int] = None) -> LoadedRun:
    """Every seed's learner state from the newest intact checkpoint of
    ``run_dir`` (or the one of ``step``), with the run's config and learner.

    Raises :class:`~dadac_jax.core.errors.CheckpointError` when ``run_dir`` holds
    no run or no intact checkpoint (of ``step``), naming what it found.
    """
    from dadac_jax.config import serialization
    from dadac_jax.training import programs

    run = Path(run_dir)
    if not run.is_dir():
        raise CheckpointError(f"{run_dir}: no such run directory")
    ckpt_dir = run / "checkpoints"
    if not ckpt_lib.list_steps(ckpt_dir):
        has_config = (run / "config.json").is_file()
        raise CheckpointError(f"{run_dir} holds no checkpoint" + (
            " (the run has not written one yet)" if has_config else " (not a run directory)"))
    step, record = _checkpoint(ckpt_dir, step)
    try:
        config = serialization.config_from_dict(record["config"])
    except (ValueError, TypeError, KeyError, AttributeError) as e:
        raise CheckpointError(f"checkpoint {ckpt_dir}/step_{step} records a config this "
                              f"version cannot read: {e}") from None
    if host_loop.is_host_env(config.env):  # a Gymnasium run: one env gives the shapes
        described = host_loop.describe(config, host_loop.maker(config))
        components, state_shape = described.components, described.state_shape
    else:
        components = programs.build(config)
        init, _ = programs.make_train_from(components)
        state_shape = jax.eval_shape(init)  # shapes only: no env, replay or learner is allocated
    try:
        learner_states = ckpt_lib.restore_part(ckpt_dir, step, state_shape, lambda s: s.learner)
    except Exception as e:  # verified bytes that are not this config's state
        raise CheckpointError(f"checkpoint {ckpt_dir}/step_{step} is intact but does not hold "
                              f"the learner of its recorded config: {e}") from e
    return LoadedRun(str(run_dir), config, components.learner, learner_states, step)


def load_policy(run_dir: str | os.PathLike, seed: int = 0, step: Optional[int] = None,
                deterministic: bool = True) -> Policy:
    """The policy of seed ``seed`` (0 .. seeds - 1) of the run in ``run_dir``,
    from its newest intact checkpoint or the one of env step ``step``.

    ``deterministic``: act with the tanh of the actor's mean (as the
    trainer's evaluations do); otherwise sample, with the ``key`` given to
    the call.
    """
    run = load_run(run_dir, step)
    seeds = run.config.seeds
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < seeds:
        raise ConfigError(f"seed {seed!r}: the run in {run_dir} has seeds 0 .. {seeds - 1} "
                          f"(PRNG seeds {run.config.seed} .. {run.config.seed + seeds - 1})")
    state = jax.tree.map(lambda x: x[seed], run.learner_states)
    return Policy(config=run.config, seed=seed, step=run.step,
                  params=run.learner.acting_params(state), learner=run.learner,
                  deterministic=bool(deterministic))
