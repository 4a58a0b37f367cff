"""Gymnasium envs on the host (dadac_envs.host): ``gym:<id>`` names, the
spaces a learner can take (the others refused by name), and the batch of
delayed envs: stepped through ``gymnasium.vector``, it gives what the
delayed envs give one by one, with the JAX transform's auto-reset (state
keys of the new episode, step keys of the step that ended)."""

from __future__ import annotations

import numpy as np
import pytest

import gymnasium as gym

from dadac_envs import host
from dadac_envs.delay_info import STEP_INFO_KEYS
from dadac_envs.gymnasium_delay import DelayedEnv
from dadac_jax.core import delays
from dadac_jax.core.errors import ConfigError


class Walk(gym.Env):
    """x <- x + a[0] (a in [-1, 1], so the host's rescaling is the identity);
    obs = [x, steps]; reward = x; terminates at x >= 4 (its time limit: :func:`walk`)."""

    def __init__(self, obs_space=None, action_space=None):
        self.observation_space = obs_space or gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = action_space or gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.integers(0, 2))  # the seed shows in the first observation
        self.n = 0
        return np.array([self.x, self.n], np.float32), {}

    def step(self, action):
        self.x += float(action[0])
        self.n += 1
        return np.array([self.x, self.n], np.float32), self.x, self.x >= 4, False, {}


def walk(limit=9):
    return gym.wrappers.TimeLimit(Walk(), limit)


def test_gym_names_keep_their_id_and_unregistered_ones_are_refused_with_the_closest():
    assert host.is_gym("gym:Pendulum-v1") and host.is_gym(" GYM:Pendulum-v1")
    assert not host.is_gym("pendulum") and not host.is_gym(None)
    assert host.canonical_name(" GYM: Pendulum-v1 ") == "gym:Pendulum-v1"
    assert host.check_registered("gym:Pendulum-v1") == "gym:Pendulum-v1"
    with pytest.raises(ConfigError, match=r"'Pendulm-v1' is not a registered Gymnasium id; "
                                          r"closest: Pendulum-v1"):
        host.check_registered("gym:Pendulm-v1")
    with pytest.raises(ValueError, match="give a Gymnasium id after gym:"):
        host.canonical_name("gym:")


@pytest.mark.parametrize("env, says", [
    (gym.make("CartPole-v1"), r"action space Discrete\(2\) is not a flat Box"),
    (Walk(action_space=gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)), "unbounded or empty"),
    (Walk(obs_space=gym.spaces.Dict({"x": gym.spaces.Box(-1, 1, (2,))})),
     "is not a flat Box vector .dict and image observations are not taken."),
    (Walk(obs_space=gym.spaces.Box(0, 255, (8, 8, 3), np.uint8)), "is not a flat Box vector"),
])
def test_spaces_a_learner_cannot_take_are_refused_by_name(env, says):
    with pytest.raises(ConfigError, match=says):
        host.check_spaces(env, "gym:test")
    with pytest.raises(ConfigError, match=says):  # before any env of the batch is built
        host.HostEnvs(lambda: env, 2, name="gym:test")


def test_the_batch_steps_as_the_delayed_envs_one_by_one_with_the_transforms_auto_reset():
    obs_d, act_d, H, count, T = [0.2, 0.5, 0.3], [0.6, 0.4], 2, 3, 80
    batch = host.HostEnvs(walk, count, obs_d, act_d, action_history=H, record_delays=True,
                          packet_ages=True)
    singles = [DelayedEnv(walk(), obs_delay=obs_d, action_delay=act_d, action_history=H,
                          record_delays=True, packet_ages=True) for _ in range(count)]
    assert (batch.observation_size, batch.action_size, batch.episode_length) == (2, 1, 9)
    assert batch.total_delay.max_delay == 3 and (batch.obs_arrivals_size,
                                                 batch.action_arrivals_size) == (3, 2)
    seeds = [11, 12, 13]
    obs, info = batch.reset(seeds)
    firsts = [env.reset(seed=s) for env, s in zip(singles, seeds)]
    assert len({float(o[0]) for o, _ in firsts} | {0.0, 1.0}) == 2  # the seeds reach the envs
    np.testing.assert_array_equal(obs, np.stack([o for o, _ in firsts]))
    assert obs.dtype == np.float32 and info["obs_age"].dtype == np.int32
    rng = np.random.default_rng(0)
    ends = 0
    for t in range(T):
        actions = rng.integers(-1, 2, (count, 1)).astype(np.float32)
        obs, reward, done, info = batch.step(actions)
        for i, env in enumerate(singles):
            o, r, te, tr, step_info = env.step(actions[i])
            assert reward[i] == pytest.approx(r) and done[i] == float(te or tr), (t, i)
            now = step_info
            if te or tr:
                ends += 1
                o, now = env.reset()
            np.testing.assert_array_equal(obs[i], o, err_msg=f"step {t}, env {i}")
            assert set(info) == set(step_info) and "obs_action_age" in info
            for k in info:  # a step key from the step, a state key from the state after it
                want = step_info[k] if k in STEP_INFO_KEYS else now[k]
                np.testing.assert_allclose(info[k][i], np.asarray(want, np.float64),
                                           err_msg=f"{k}, step {t}, env {i}")
    assert ends >= 2 * count
    batch.close()


def test_the_delays_reach_the_envs_and_their_arrivals_are_reported():
    pmf = np.asarray(delays.get("double_gaussian").pmf, np.float64)
    batch = host.HostEnvs(lambda: walk(10**6), 4, pmf, None, record_delays=True)
    batch.reset(range(4))
    drawn, arrived = np.zeros(len(pmf)), np.zeros(len(pmf))
    for _ in range(500):
        _, _, _, info = batch.step(np.zeros((4, 1), np.float32))
        np.add.at(drawn, info["obs_delay_sample"], 1)
        arrived += info["obs_arrivals"].sum(0)
        assert np.all(info["action_arrivals"][:, 0] == 1)  # no action delay: one packet, at once
    # every packet arrives once, within the largest delay: the counts lag the draws by the
    # packets still in flight
    assert 0 <= (drawn - arrived).sum() <= 4 * (len(pmf) - 1)
    np.testing.assert_allclose(drawn / drawn.sum(), pmf, atol=0.03)
    batch.close()


def test_pendulum_steps_as_gymnasiums_pendulum_v1_through_the_two_paths():
    """The pure-JAX ``pendulum`` in the JAX transform and Gymnasium's
    ``Pendulum-v1`` as the host loop builds it (actions rescaled, then
    :class:`DelayedEnv`), fed the same actions, delay draws and initial
    states: the same observations, rewards, ages and episode ends, to float
    tolerance (float32 against Gymnasium's float64 physics)."""
    import jax
    import jax.numpy as jnp

    import dadac_envs

    T = 500  # two and a half episodes of 200 steps
    obs_d, act_d = delays.get("gamma"), delays.uniform(0, 2)
    jenv = dadac_envs.make("pendulum", obs_delay=obs_d, action_delay=act_d, record_delays=True)
    actions = np.random.default_rng(3).uniform(-1, 1, (T, 1)).astype(np.float32)

    def body(s, a):
        s = jenv.step(s, a)
        return s, (s.obs, s.reward, s.done, s.info, s.pipeline_state)

    s0 = jenv.reset(jax.random.PRNGKey(5))
    _, (j_obs, j_rew, j_done, j_info, j_sim) = jax.tree.map(
        np.asarray, jax.jit(lambda s, a: jax.lax.scan(body, s, a))(s0, jnp.asarray(actions)))
    draws = iter(zip(j_info["action_delay_sample"].tolist(), j_info["obs_delay_sample"].tolist()))
    starts = iter([np.asarray(s0.pipeline_state)] + [j_sim[t] for t in np.nonzero(j_done)[0]])

    class StartAt(gym.Wrapper):  # each episode from the JAX episode's initial [th, thdot]
        def reset(self, **kwargs):
            self.env.reset(**kwargs)
            self.env.unwrapped.state = np.asarray(next(starts), np.float64)
            return self.env.unwrapped._get_obs(), {}

    genv = DelayedEnv(gym.wrappers.RescaleAction(StartAt(gym.make("Pendulum-v1")), np.float32(-1),
                                                 np.float32(1)),
                      obs_delay=obs_d.pmf, action_delay=act_d.pmf, delay_source=lambda: next(draws))
    obs, _ = genv.reset()
    np.testing.assert_allclose(obs, np.asarray(s0.obs), atol=1e-6)
    ends = 0
    for t in range(T):
        o, r, te, tr, info = genv.step(actions[t])
        assert r == pytest.approx(float(j_rew[t]), abs=2e-3), t
        assert (te, tr) == (False, bool(j_done[t])), t  # a time limit, never a termination
        if tr:
            ends += 1
            o, info = genv.reset()
        np.testing.assert_allclose(o, j_obs[t], atol=2e-3, err_msg=f"step {t}")
        assert (info["obs_age"], info["action_age"]) == (j_info["obs_age"][t],
                                                         j_info["action_age"][t]), t
    assert ends == 2
