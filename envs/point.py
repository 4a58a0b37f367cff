"""A 1-D point that must reach and stay at 0: the cheapest delayed-control task.

    x_0 ~ U[-1.5, 1.5],   x' = clip(x + 0.25 a, -2, 2),   reward = -|x'|,   obs = [x]

Actions are in [-1, 1]; no termination; a 25-step time limit by default
(:attr:`PointReach.episode_length`, applied by :func:`envs.make` with
:class:`dadac_envs.interface.EpisodeWrapper`). Under a delay ``d`` the delayed observation plus the
last ``d`` actions determine the current position exactly (away from the
walls), so it separates delay-aware learners from naive ones in seconds:
the tests and quick comparisons use it. Per 25-step episode a uniform random
policy scores about -23, the untrained actor (action ~0) about -17, a policy
acting on the true position about -1.2.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from .interface import Env, State

__all__ = ["PointReach"]

_F32 = jnp.float32


class PointReach(Env):
    """x' = clip(x + speed * a, -bound, bound), reward -|x'|."""

    #: Default time limit (applied by ``envs.make``).
    episode_length = 25
    observation_size = 1
    action_size = 1
    backend = "jax"

    def __init__(self, speed: float = 0.25, bound: float = 2.0, start: float = 1.5):
        self.speed, self.bound, self.start = float(speed), float(bound), float(start)

    def reset(self, rng: jax.Array) -> State:
        x = jax.random.uniform(rng, (), _F32, -self.start, self.start)
        zero = jnp.zeros((), _F32)
        return State(pipeline_state=x[None], obs=x[None], reward=zero, done=zero, metrics={},
                     info={})

    def step(self, state: State, action: jax.Array) -> State:
        a = jnp.reshape(jnp.asarray(action, _F32), (-1,))[0]
        x = jnp.clip(state.pipeline_state[0] + self.speed * a, -self.bound, self.bound)
        return state.replace(pipeline_state=x[None].astype(_F32), obs=x[None].astype(_F32),
                             reward=(-jnp.abs(x)).astype(_F32), done=jnp.zeros((), _F32))
