"""MuJoCo Playground's DM Control Suite as Brax MJX envs: ``playground:CheetahRun``.

`MuJoCo Playground <https://github.com/google-deepmind/mujoco_playground>`_
(PyPI ``playground``, the extra ``pip install -e ".[playground]"``) keeps
the maintained MJX tasks. Its DM Control Suite (:data:`DM_CONTROL_SIZES`)
ships its models inside the package; every task is built with MJX's JAX
implementation (``impl="jax"``, which runs on CPU and GPU alike) and
adapted to the env interface the delay transform wraps
(:class:`PlaygroundEnv`), so it compiles end to end like the Brax tasks.

* Observations: a flat vector. A task whose observation is a dict is
  flattened in a fixed order: its keys sorted, each value raveled
  (row-major), concatenated. Image observations (``pixels/...`` keys, the
  vision variants) are refused.
* Episodes: Playground's own time limit (``episode_length``, 1000 control
  steps for every suite task; a control step is the task's ``ctrl_dt``),
  by :class:`dadac_envs.interface.EpisodeWrapper` like the Brax tasks; ``done`` from the task
  itself (a non-finite state) is a termination.
* Refused: the locomotion and manipulation suites. Loading any of them
  fetches the ``mujoco_menagerie`` model repository at run time (a ``git
  clone`` into the installed package), which a training run must not depend
  on.
"""

from __future__ import annotations

import math
from typing import Dict, Optional

import jax.numpy as jnp
from .interface import Env, State

from dadac_jax.core.errors import ConfigError

PREFIX = "playground:"
INSTALL = 'pip install -e ".[playground]"  (MuJoCo Playground, PyPI "playground")'

#: DM Control Suite task -> ``(observation size, action size)`` as Playground
#: 0.2 builds it (a built model checks it: tests/envs/test_playground.py).
DM_CONTROL_SIZES: Dict[str, tuple] = {
    "AcrobotSwingup": (6, 1), "AcrobotSwingupSparse": (6, 1), "BallInCup": (8, 2),
    "CartpoleBalance": (5, 1), "CartpoleBalanceSparse": (5, 1), "CartpoleSwingup": (5, 1),
    "CartpoleSwingupSparse": (5, 1), "CheetahRun": (17, 6), "FingerSpin": (9, 2),
    "FingerTurnEasy": (12, 2), "FingerTurnHard": (12, 2), "FishSwim": (24, 5),
    "HopperHop": (15, 4), "HopperStand": (15, 4), "HumanoidStand": (67, 21),
    "HumanoidWalk": (67, 21), "HumanoidRun": (67, 21), "PendulumSwingup": (3, 1),
    "PointMass": (4, 2), "ReacherEasy": (6, 2), "ReacherHard": (6, 2),
    "SwimmerSwimmer6": (25, 5), "WalkerRun": (24, 6), "WalkerStand": (24, 6),
    "WalkerWalk": (24, 6),
}
#: Playground's time limit of every DM Control Suite task, in control steps.
DEFAULT_EPISODE_LENGTH = 1000

_BY_LOWER = {n.lower(): n for n in DM_CONTROL_SIZES}


def names() -> list[str]:
    """The ``playground:`` names :func:`envs.make` accepts."""
    return [PREFIX + n for n in sorted(DM_CONTROL_SIZES)]


def is_playground(name) -> bool:
    """Whether ``name`` is a ``playground:`` name (registered or not)."""
    return isinstance(name, str) and name.strip().lower().startswith(PREFIX)


def _download_suites() -> Dict[str, str]:
    """Task name -> suite, for the Playground suites that fetch models at run
    time (empty without Playground installed)."""
    try:
        from mujoco_playground import locomotion, manipulation
    except ImportError:
        return {}
    return {**{n: "locomotion" for n in locomotion.ALL_ENVS},
            **{n: "manipulation" for n in manipulation.ALL_ENVS}}


def canonical_name(name: str) -> str:
    """``playground:<Task>`` with the task's own spelling (names are matched
    case-insensitively); a ``ValueError`` naming the value otherwise."""
    task = name.strip()[len(PREFIX):].strip()
    if task.lower() in _BY_LOWER:
        return PREFIX + _BY_LOWER[task.lower()]
    suite = {n.lower(): s for n, s in _download_suites().items()}.get(task.lower())
    if suite:
        raise ValueError(
            f"env {name!r}: Playground's {suite} tasks fetch the mujoco_menagerie model "
            f"repository at run time (a git clone into the installed package), so they are not "
            f"offered; the DM Control Suite tasks ship with the package: "
            f"{', '.join(names())}")
    raise ValueError(f"unknown Playground task {name!r}; valid: {', '.join(names())}")


def require(name: str) -> None:
    """Refuses (:class:`~dadac_jax.core.errors.ConfigError`, with the install
    command) the env ``name`` when Playground is not installed."""
    try:
        import mujoco_playground  # noqa: F401
    except ImportError as e:
        raise ConfigError(f"env {name!r} needs MuJoCo Playground, which is not installed ({e}): "
                          f"{INSTALL}") from None


def flatten_obs(obs, name: str = "the env"):
    """A dict observation as one vector (keys sorted, values raveled); an
    array unchanged; image observations (``pixels...`` keys) refused (when
    ``reset`` is traced, before anything compiles)."""
    if not isinstance(obs, dict):
        return obs
    images = [k for k in sorted(obs) if k.startswith("pixels")]
    if images:
        raise ConfigError(f"env {name!r} observes images ({', '.join(images)}), which the learner "
                          f"cannot take")
    return jnp.concatenate([jnp.ravel(obs[k]) for k in sorted(obs)])


def make(name: str, **config_overrides):
    """The Playground task ``name`` (``playground:<Task>``) as an ``Env``
    (unbatched, no time limit) and its episode length."""
    task = canonical_name(name)[len(PREFIX):]
    require(name)
    from mujoco_playground import registry

    env = registry.load(task, config_overrides={"impl": "jax", **config_overrides})
    return PlaygroundEnv(env, name=PREFIX + task), int(env._config.episode_length)


class PlaygroundEnv(Env):
    """A Playground ``MjxEnv`` behind the env interface (:mod:`dadac_envs.interface`): its
    ``mjx.Data`` is the state's ``pipeline_state``; ``obs``, ``reward``,
    ``done``, ``metrics`` and ``info`` carry over (the observation flattened
    by :func:`flatten_obs`; a suite task's ``step`` computes its observation
    from the physics, never from the one before)."""

    def __init__(self, env, name: str = ""):
        self.playground_env, self.name = env, name

    @property
    def observation_size(self) -> int:
        size = self.playground_env.observation_size
        if isinstance(size, dict):
            return sum(math.prod(s) if isinstance(s, tuple) else int(s) for s in size.values())
        return int(size)

    @property
    def action_size(self) -> int:
        return int(self.playground_env.action_size)

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self):
        return self.playground_env.dt

    def _to_brax(self, s) -> State:
        return State(pipeline_state=s.data, obs=flatten_obs(s.obs, self.name), reward=s.reward,
                     done=s.done, metrics=s.metrics, info=s.info)

    def reset(self, rng) -> State:
        return self._to_brax(self.playground_env.reset(rng))

    def step(self, state: State, action) -> State:
        from mujoco_playground import State as PlaygroundState

        s = PlaygroundState(data=state.pipeline_state, obs=state.obs, reward=state.reward,
                            done=state.done, metrics=state.metrics, info=state.info)
        return self._to_brax(self.playground_env.step(s, action))


def sizes(name: str) -> Optional[tuple]:
    """``(observation size, action size)`` of a suite task without building it."""
    return DM_CONTROL_SIZES.get(canonical_name(name)[len(PREFIX):])
