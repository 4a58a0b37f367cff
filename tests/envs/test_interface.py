"""The env interface (``dadac_envs.interface``) against Brax's: the time
limit keeps the same state and ``info`` step for step, Brax's envs step
through it, and a pure-JAX run never imports Brax or MuJoCo."""

from __future__ import annotations

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env as BraxEnv
from brax.envs.base import State as BraxState
from brax.envs.wrappers.training import EpisodeWrapper as BraxEpisodeWrapper

from dadac_envs.interface import Env, EpisodeWrapper, State


def _counter(base, state_cls):
    """x' = x + a; reward x'; terminates when x' >= 5; two metrics (one named
    ``reward``, which the time limit does not total)."""

    class Counter(base):
        def reset(self, rng):
            z = jnp.zeros((), jnp.float32)
            x0 = jax.random.uniform(rng, (), jnp.float32, 0.0, 1.0)
            return state_cls(pipeline_state=x0, obs=x0[None], reward=z, done=z,
                             metrics={"x": x0, "reward": z}, info={"mine": z})

        def step(self, state, action):
            x = state.pipeline_state + action[0]
            return state.replace(pipeline_state=x, obs=x[None], reward=x,
                                 done=(x >= 5.0).astype(jnp.float32),
                                 metrics={"x": x, "reward": x})

        observation_size, action_size, backend = 1, 1, "jax"

    return Counter()


def _rollout(env, actions, key):
    state = env.reset(key)
    out = [state]
    step = jax.jit(env.step)
    for a in actions:
        state = step(state, a)
        out.append(state)
        if float(state.done) > 0:  # a new episode as Brax's auto-reset starts one: info kept
            z = jnp.zeros((), jnp.float32)
            state = state.replace(pipeline_state=z, obs=z[None], done=z,
                                  info={**state.info, "steps": z})
    return out


def _leaves(state):
    return {jax.tree_util.keystr(p): np.asarray(v)
            for p, v in jax.tree_util.tree_flatten_with_path(
                (state.pipeline_state, state.obs, state.reward, state.done, state.metrics,
                 state.info))[0]}


@pytest.mark.parametrize("repeat", [1, 3])
def test_the_time_limit_agrees_with_brax_step_for_step(repeat):
    rng = np.random.default_rng(repeat)
    scale = np.where(np.arange(40) // 6 % 2, 2.0, 0.3)[:, None] / repeat  # long and short episodes
    actions = jnp.asarray(rng.uniform(0.0, 1.0, (40, 1)) * scale, jnp.float32)
    ours = _rollout(EpisodeWrapper(_counter(Env, State), 6 * repeat, repeat), actions, jax.random.PRNGKey(3))
    theirs = _rollout(BraxEpisodeWrapper(_counter(BraxEnv, BraxState), 6 * repeat, repeat), actions,
                      jax.random.PRNGKey(3))
    assert len(ours) == len(theirs) > 40
    ends = {"terminated": 0, "truncated": 0}
    for a, b in zip(ours, theirs):
        la, lb = _leaves(a), _leaves(b)
        assert la.keys() == lb.keys()
        for k in la:
            np.testing.assert_array_equal(la[k], lb[k], err_msg=k)
            assert la[k].dtype == lb[k].dtype, k
        if float(a.done) > 0:
            ends["truncated" if float(a.info["truncation"]) > 0 else "terminated"] += 1
    assert ends["terminated"] > 0 and ends["truncated"] > 0  # both ends were compared


def test_the_time_limit_does_not_change_the_callers_state():
    env = EpisodeWrapper(_counter(Env, State), 6, 1)
    s0 = env.reset(jax.random.PRNGKey(0))
    before = _leaves(s0)
    env.step(s0, jnp.ones(1))
    assert {k: v.tolist() for k, v in _leaves(s0).items()} == {k: v.tolist()
                                                              for k, v in before.items()}


def test_wrapper_forwards_attributes_and_unwraps():
    raw = _counter(Env, State)
    env = EpisodeWrapper(raw, 6, 1)
    assert env.unwrapped is raw and env.observation_size == 1 and env.backend == "jax"
    with pytest.raises(AttributeError, match="no_such"):
        env.no_such


def test_a_pure_jax_run_imports_neither_brax_nor_mujoco():
    code = ("import sys, dadac_jax, dadac_envs\n"
            "for name in ('pendulum', 'point'):\n"
            "    env = dadac_envs.make(name, obs_delay='double_gaussian')\n"
            "    env.step(env.reset(__import__('jax').random.PRNGKey(0)), __import__('jax').numpy.zeros(1))\n"
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'brax', 'mujoco', 'mujoco_playground'}))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
