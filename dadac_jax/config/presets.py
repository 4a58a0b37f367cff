"""The named configurations: ``presets.make("fast", env="pendulum")``.

* ``paper``: the paper's hyperparameter table (1 update per env step for
  1e6 env steps, uniform-random warm-up, alpha0 = 0.2, ...).
* ``official``: the choices of the authors' PyTorch code that made the
  paper's curves, where the text leaves them open (both public releases,
  bc645c5's ``dadac.py`` and the AAMAS 2026 ``d2ac.py``, make every one of
  them alike, the ``one`` discount included): 20 envs stepped together
  and one update per iteration (1 update per 20 env steps) for 1e6 updates,
  the ``one`` discount, alpha0 = e, actor log-std <= 0.5, a Polyak-averaged
  target policy, the exact GELU, warm-up under the initial policy,
  evaluation every 5,000 iterations (100,000 env steps) over 10 episodes.
  The critic stays this project's (DSAC-T's twin Gaussian critic and loss);
  the authors' single critic with a fixed TD bound is not implemented.
* ``fast``: small nets and budget, for the cheap env and quick checks.
"""

from __future__ import annotations

import math

from dadac_jax.agent import algorithms
from dadac_jax.agent.learner_config import LearnerConfig
from dadac_jax.config.train_config import TrainConfig

__all__ = ["PRESETS", "make", "algos"]


def _paper(env: str, algo: str) -> TrainConfig:
    return TrainConfig(env=env, learner=LearnerConfig(algo=algo))


def _official(env: str, algo: str) -> TrainConfig:
    learner = LearnerConfig(algo=algo, discount_mode="one", init_alpha=math.e, log_std_max=0.5,
                            target_policy=True, activation="gelu_exact")
    return TrainConfig(env=env, learner=learner, num_envs=20, utd=1 / 20,
                       total_steps=20_000_000, warmup_steps=10_000, warmup_actions="policy",
                       replay_size=1_000_000, chunk_steps=2_000, eval_every=100_000,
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
