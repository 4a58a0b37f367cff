"""Gymnasium ``Pendulum-v1`` as a cheap pure-JAX environment.

Dynamics and reward follow Gymnasium's ``Pendulum-v1`` exactly (g = 10,
m = 1, l = 1, dt = 0.05, max speed 8, max torque 2):

  u      = clip(2 * a, -2, 2)            # a in [-1, 1], the Brax convention
  reward = -(angle_normalize(th)^2 + 0.1 thdot^2 + 0.001 u^2)   # from the old state
  thdot' = clip(thdot + (3 g / (2 l) sin th + 3 / (m l^2) u) dt, -8, 8)
  th'    = th + thdot' dt
  obs    = [cos th', sin th', thdot']

Action input: like every Brax env the action is in [-1, 1]; it is mapped to
the torque ``u = 2 a`` and clipped to Gymnasium's ``[-2, 2]``, so Gymnasium's
torque ``u`` corresponds to the action ``u / 2``.

Reset draws ``th ~ U[-pi, pi]`` and ``thdot ~ U[-1, 1]``. The env never
terminates (``done`` is always 0); episodes are ended by a time limit, 200 steps
by default (:attr:`Pendulum.episode_length`), which :func:`envs.make` applies
with :class:`dadac_envs.interface.EpisodeWrapper` (truncation).

``pipeline_state`` is the float32 vector ``[th, thdot]``. ``reset`` and
``step`` return pytrees of identical structure, dtypes and (non-weak) types,
so a jitted step fed its own output compiles once.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from .interface import Env, State

__all__ = ["Pendulum", "angle_normalize"]

_F32 = jnp.float32


def angle_normalize(x: jax.Array) -> jax.Array:
    """Maps an angle to ``[-pi, pi)`` as Gymnasium does."""
    return ((x + np.pi) % (2 * np.pi)) - np.pi


class Pendulum(Env):
    """Gymnasium Pendulum-v1 (swing-up) behind the env interface (:mod:`dadac_envs.interface`)."""

    #: Gymnasium's time limit for Pendulum-v1 (applied by ``envs.make``).
    episode_length = 200

    def __init__(self, g: float = 10.0, m: float = 1.0, l: float = 1.0, dt: float = 0.05,
                 max_speed: float = 8.0, max_torque: float = 2.0):
        self.g, self.m, self.l, self.dt = float(g), float(m), float(l), float(dt)
        self.max_speed, self.max_torque = float(max_speed), float(max_torque)

    @staticmethod
    def _obs(th: jax.Array, thdot: jax.Array) -> jax.Array:
        return jnp.stack([jnp.cos(th), jnp.sin(th), thdot]).astype(_F32)

    def reset(self, rng: jax.Array) -> State:
        th_key, thdot_key = jax.random.split(rng)
        th = jax.random.uniform(th_key, (), _F32, -np.pi, np.pi)
        thdot = jax.random.uniform(thdot_key, (), _F32, -1.0, 1.0)
        zero = jnp.zeros((), _F32)
        return State(
            pipeline_state=jnp.stack([th, thdot]).astype(_F32),
            obs=self._obs(th, thdot),
            reward=zero,
            done=zero,
            metrics={},
            info={},
        )

    def step(self, state: State, action: jax.Array) -> State:
        th, thdot = state.pipeline_state[0], state.pipeline_state[1]
        a = jnp.reshape(jnp.asarray(action, _F32), (-1,))[0]
        u = jnp.clip(self.max_torque * a, -self.max_torque, self.max_torque)
        cost = angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * u**2
        new_thdot = thdot + (3.0 * self.g / (2.0 * self.l) * jnp.sin(th)
                             + 3.0 / (self.m * self.l**2) * u) * self.dt
        new_thdot = jnp.clip(new_thdot, -self.max_speed, self.max_speed)
        new_th = th + new_thdot * self.dt
        return state.replace(
            pipeline_state=jnp.stack([new_th, new_thdot]).astype(_F32),
            obs=self._obs(new_th, new_thdot),
            reward=(-cost).astype(_F32),
            done=jnp.zeros((), _F32),
        )

    @property
    def observation_size(self) -> int:
        return 3

    @property
    def action_size(self) -> int:
        return 1

    @property
    def backend(self) -> str:
        return "jax"
