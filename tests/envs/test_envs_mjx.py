"""One real MJX env (Brax hopper) through envs.make: a few delayed steps.

Slow on CPU the first time (env construction plus two MJX compiles, ~45 s);
the persistent compile cache makes reruns take seconds. One module-scoped env
and one jitted reset/step pair are shared by all tests here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dadac_envs as envs

pytestmark = [pytest.mark.slow,  # and one xdist worker computes its module fixtures
              pytest.mark.xdist_group("test_envs_mjx")]

N = 2          # batch
LENGTH = 3     # a short time limit so an auto-reset happens within a few steps
H = 2


@pytest.fixture(scope="module")
def hopper():
    env = envs.make("hopper", obs_delay="gamma", action_delay="fixed:1", episode_length=LENGTH,
                    action_history=H)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    s0 = reset(jax.random.split(jax.random.PRNGKey(0), N))
    states = [s0]
    rng = np.random.default_rng(0)
    for _ in range(12):
        a = jnp.asarray(rng.uniform(-1, 1, (N, env.action_size)), jnp.float32)
        states.append(step(states[-1], a))
    jax.block_until_ready(states[-1])
    return env, step, states


def test_registry_names_exist_in_brax():
    from brax import envs as brax_envs

    for name in envs.BRAX_ENVS.values():
        assert name in brax_envs._envs, name


@pytest.mark.slow
def test_the_sizes_describe_gives_are_the_built_models():
    """``describe``'s table (what ``--list`` prints) against each model built."""
    for name in envs.BRAX_ENVS:
        assert envs.describe(name) == envs.describe(name, build=True), name


def test_hopper_api(hopper):
    env, _, _ = hopper
    assert env.backend == "mjx"
    assert env.observation_size == 11 and env.action_size == 3
    assert env.episode_length == LENGTH and env.sim_reset == "cached"
    assert env.total_delay.max_delay == 7


def test_hopper_shapes_info_and_compile_once(hopper):
    env, step, states = hopper
    assert step._cache_size() == 1  # a jitted step fed its own output: one compile
    leaves0 = [(x.shape, x.dtype, x.weak_type) for x in jax.tree.leaves(states[0])]
    for s in states:
        assert [(x.shape, x.dtype, x.weak_type) for x in jax.tree.leaves(s)] == leaves0
        assert s.obs.shape == (N, 11) and s.obs.dtype == jnp.float32
        assert s.reward.shape == (N,) and s.done.shape == (N,) and s.done.dtype == jnp.float32
        assert set(s.info) == {"obs_age", "action_age", "true_obs", "env_reward", "env_terminated",
                               "env_truncated", "env_stepped", "terminated",
                               "truncated", "next_obs", "next_true_obs", "action_history",
                               "next_action_history", "obs_arrivals", "action_arrivals"}
        assert s.info["true_obs"].shape == (N, 11)
        assert s.info["action_history"].shape == (N, H, 3)
        assert np.all(np.isfinite(np.asarray(s.obs)))
    # Fresh start: initial observation delivered at once.
    np.testing.assert_array_equal(states[0].obs, states[0].info["true_obs"])
    # Action delay fixed(1): applied action one step old once past the start.
    np.testing.assert_array_equal(states[1].info["action_age"], 1)


def test_hopper_delay_and_auto_reset(hopper):
    _, _, states = hopper
    done = np.stack([np.asarray(s.done) for s in states[1:]])
    env_rew = np.stack([np.asarray(s.info["env_reward"]) for s in states[1:]])
    rew = np.stack([np.asarray(s.reward) for s in states[1:]])
    for i in range(N):
        ends = np.nonzero(done[:, i])[0]
        assert len(ends) >= 1, "the 3-step time limit must end an episode within 12 steps"
        e = ends[0]
        # Physics ran LENGTH steps, then froze until the flagged packet arrived.
        assert np.count_nonzero(env_rew[: e + 1, i]) <= LENGTH
        np.testing.assert_allclose(rew[: e + 1, i].sum(), env_rew[: e + 1, i].sum(), rtol=1e-5,
                                   atol=1e-5)
        after = states[e + 1]
        # Cached simulator reset: back to this env's initial state, clean queues.
        np.testing.assert_array_equal(after.obs[i], states[0].obs[i])
        np.testing.assert_array_equal(after.pipeline_state.q[i], states[0].pipeline_state.q[i])
        assert int(after.info["obs_age"][i]) == 0 and int(after.delay.t[i]) == 0
        np.testing.assert_array_equal(after.info["action_history"][i], 0.0)
        assert float(after.info["truncated"][i]) + float(after.info["terminated"][i]) == 1.0


def test_raw_brax_step_is_weak_typed_wrapper_is_not(hopper):
    """Why the wrapper canonicalises: Brax's raw step returns weak-typed leaves
    (e.g. ``done``) where reset returns strong ones (traced only, no compile)."""
    env, _, states = hopper
    sim = env.env
    key = jax.random.PRNGKey(0)
    reset_avals = jax.make_jaxpr(sim.reset)(key).out_avals
    s = jax.eval_shape(sim.reset, key)
    step_avals = jax.make_jaxpr(sim.step)(s, jnp.zeros(3)).out_avals
    assert not any(a.weak_type for a in reset_avals)
    assert any(a.weak_type for a in step_avals)
    d = jax.eval_shape(env.reset, key)
    wrapped = jax.make_jaxpr(env.step)(d, jnp.zeros(3)).out_avals
    assert not any(a.weak_type for a in wrapped)
    assert [(a.shape, a.dtype) for a in wrapped] == [
        (x.shape[1:], x.dtype) for x in jax.tree.leaves(states[0])]
