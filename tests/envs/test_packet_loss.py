"""Packet loss on both env paths: a lost packet never arrives (the agent
keeps its newest arrived packet, the simulator its last applied action), is
reported lost when its ring slot comes round, and its reward still reaches
the agent. Checked step by step against the plain-Python packet model of
``test_reference_sim`` fed the delays and losses each path drew (a lost
packet: an infinite delay), and the loss rate against its probability."""

from __future__ import annotations

import math
import zlib

import gymnasium as gym
import jax
import numpy as np
import pytest

from dadac_envs.delay import DelayWrapper
from dadac_envs.gymnasium_delay import DelayedEnv
from dadac_envs.interface import EpisodeWrapper
from tests.envs.test_reference_sim import (CounterEnv, ReferenceDelayedEnv, TERM_ACTION, _actions,
                                           _rollout)

T, L = 600, 17
CASES = [  # obs delay, action delay, obs loss, action loss
    ("obs", "gamma", None, 0.3, 0.0),
    ("action", None, "uniform:0:3", 0.0, 0.3),
    ("both_markov", "bursty_link", "fixed:1", 0.2, 0.1),
]


class HostCounter(gym.Env):
    """CounterEnv on the host: obs = [steps, applied action, episode id]."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    action_space = gym.spaces.Box(-10.0, 10.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = np.array([0.0, 0.0, float(self.np_random.integers(0, 1_000_000))], np.float32)
        return self.s.copy(), {}

    def step(self, action):
        u = float(action[0])
        self.s = np.array([self.s[0] + 1, u, self.s[2]], np.float32)
        return self.s.copy(), u, u == TERM_ACTION, self.s[0] >= L, {}


def _jax_run(label, obs_delay, action_delay, obs_loss, action_loss):
    env = DelayWrapper(EpisodeWrapper(CounterEnv(), L, 1), obs_delay, action_delay,
                       record_delays=True, obs_loss=obs_loss, action_loss=action_loss)
    actions = _actions(zlib.crc32(label.encode()), T)
    s0, (obs, rew, done, info) = _rollout(env, jax.random.PRNGKey(5), actions)
    steps = [{k: v[t] for k, v in info.items()} | dict(obs=obs[t], reward=rew[t], done=done[t])
             for t in range(T)]
    return actions, np.asarray(s0.obs), steps, env.obs_arrivals_size, env.action_arrivals_size


def _host_run(label, obs_delay, action_delay, obs_loss, action_loss):
    from dadac_jax.core import delays
    from dadac_envs.host import _channel

    env = DelayedEnv(HostCounter(), _channel(delays.resolve(obs_delay)),
                     _channel(delays.resolve(action_delay)), record_delays=True,
                     obs_loss=obs_loss, action_loss=action_loss, seed=3)
    actions = _actions(zlib.crc32(label.encode()), T)
    first, _ = env.reset(seed=3)
    steps = []
    for a in actions:
        o, r, term, trunc, info = env.step(np.array([a], np.float32))
        if term or trunc:
            o, _ = env.reset()
        steps.append(dict(info, obs=o, reward=r, done=float(term or trunc)))
    return actions, first, steps, env.obs_arrivals_size, env.action_arrivals_size


@pytest.mark.parametrize("run", [_jax_run, _host_run], ids=["jax", "host"])
@pytest.mark.parametrize("label, obs_delay, action_delay, obs_loss, action_loss", CASES,
                         ids=[c[0] for c in CASES])
def test_lost_packets_never_arrive_are_counted_and_their_rewards_reach_the_agent(
        run, label, obs_delay, action_delay, obs_loss, action_loss):
    actions, first, steps, k_o1, k_a1 = run(label, obs_delay, action_delay, obs_loss, action_loss)
    ref = ReferenceDelayedEnv(L)
    ref.reset(float(first[2]))
    lost_sent = {"obs": {}, "action": {}}  # per episode step: was its packet lost
    counted = {"obs": 0, "action": 0}
    t_ep, episodes, env_total, agent_total = 0, 0, 0.0, 0.0
    for t, (a, got) in enumerate(zip(actions, steps)):
        lost = {ch: bool(got.get(f"{ch}_loss_sample", 0)) for ch in ("obs", "action")}
        r = ref.step(float(a), math.inf if lost["action"] else int(got["action_delay_sample"]),
                     math.inf if lost["obs"] else int(got["obs_delay_sample"]))
        where = f"{label} step {t}"
        assert got["reward"] == pytest.approx(r["reward"], abs=1e-4), where
        assert got["done"] == r["done"], where
        np.testing.assert_array_equal(got["next_obs"], r["next_obs"], err_msg=where)
        assert got["env_reward"] == r["env_reward"], where
        for ch, size in (("obs", k_o1), ("action", k_a1)):
            lost_sent[ch][t_ep] = lost[ch]
            if f"{ch}_lost" in got:  # found lost when its slot comes round: sent size steps ago
                expect = int(lost_sent[ch].get(t_ep - size, False))
                assert got[f"{ch}_lost"] == expect, (where, ch)
                counted[ch] += expect
            expect = np.bincount(r[f"{ch}_arrivals"], minlength=size) if r[f"{ch}_arrivals"] else 0
            np.testing.assert_array_equal(got[f"{ch}_arrivals"], expect, err_msg=f"{where} {ch}")
        env_total += r["env_reward"]
        agent_total += got["reward"]
        t_ep += 1
        if r["done"]:  # every episode's rewards arrive whole, lost packets' included
            assert agent_total == pytest.approx(env_total, abs=1e-3), where
            env_total = agent_total = 0.0
            episodes += 1
            ref.reset(float(got["obs"][2]))
            t_ep, lost_sent = 0, {"obs": {}, "action": {}}
        else:
            np.testing.assert_array_equal(got["obs"], r["obs"], err_msg=where)
            assert got["obs_age"] == r["obs_age"] and got["action_age"] == r["action_age"], where
    assert episodes >= 15, episodes
    for ch, p in (("obs", obs_loss), ("action", action_loss)):
        drawn = np.mean([s.get(f"{ch}_loss_sample", 0) for s in steps])
        assert drawn == pytest.approx(p, abs=0.06), (ch, drawn)
        assert (counted[ch] > 10) == (p > 0), (ch, counted[ch])
    if obs_loss >= 0.3:  # the held observation can be older than the largest delay
        assert max(s["obs_age"] for s in steps) > k_o1 - 1


@pytest.mark.parametrize("bad", [-0.1, 1.0, 1.5, math.nan, "0.1", True])
def test_a_loss_outside_0_1_is_refused_naming_it(bad):
    with pytest.raises(ValueError, match=r"obs_loss must be in \[0, 1\), got"):
        DelayWrapper(CounterEnv(), "gamma", obs_loss=bad)
    with pytest.raises(ValueError, match=r"action_loss must be in \[0, 1\), got"):
        DelayedEnv(HostCounter(), action_loss=bad)
