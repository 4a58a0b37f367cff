"""Sensor groups on both env paths: ranges of observation components, each
behind a delay of its own. The delivered observation stitches each group's
newest arrived packet into the observation channel's; the reward and the
flags travel with the observation channel. Checked step by step against
the plain-Python packet model of ``test_reference_sim`` (the observation
channel) plus a plain-Python model of each group, fed the delays each path
drew; the groups' delays against their PMFs; the refusals."""

from __future__ import annotations

import re
import zlib

import jax
import numpy as np
import pytest

from dadac_jax.core import delays
from dadac_envs.delay import DelayWrapper
from dadac_envs.gymnasium_delay import DelayedEnv
from dadac_envs.host import _channel, _sensors
from dadac_envs.interface import EpisodeWrapper
from tests.envs.test_packet_loss import HostCounter
from tests.envs.test_reference_sim import CounterEnv, ReferenceDelayedEnv, _actions, _rollout

T, L = 600, 17  # L: HostCounter's time limit too
CASES = [  # obs delay, action delay, sensor groups
    ("two_groups", "gamma", "uniform:0:2", ["u=1:2=uniform:0:4", "n=0:1=fixed:3"]),
    ("markov_group", "fixed:1", None, ["u=1:2=bursty_link"]),
    ("all_grouped", None, "fixed:1", ["b=2:3=fixed:2", "a=0:2=pmf:0.2,0.3,0.5"]),
]


class SensorModel:
    """Each group's packets, literally: a list in flight and the held one."""

    def __init__(self, groups):
        self.groups = groups

    def reset(self, obs):
        self.flight = [[] for _ in self.groups]
        self.held = [(-1, list(obs[g.start:g.stop])) for g in self.groups]

    def step(self, t, sim_obs, drawn):
        for i, (g, d) in enumerate(zip(self.groups, drawn)):
            self.flight[i].append((t, t + int(d), list(sim_obs[g.start:g.stop])))
            arrived = [p for p in self.flight[i] if p[1] <= t]
            self.flight[i] = [p for p in self.flight[i] if p[1] > t]
            if arrived:
                newest = max(arrived, key=lambda p: p[0])
                if newest[0] > self.held[i][0]:  # older late arrivals are dropped
                    self.held[i] = (newest[0], newest[2])

    def stitch(self, obs):
        out = list(obs)
        for g, (_, comps) in zip(self.groups, self.held):
            out[g.start:g.stop] = comps
        return out

    def ages(self, t):
        return [t - sent for sent, _ in self.held]


def _jax_run(label, obs_delay, action_delay, groups):
    env = DelayWrapper(EpisodeWrapper(CounterEnv(), L, 1), obs_delay, action_delay,
                       record_delays=True, sensor_delays=groups)
    s0, (obs, rew, done, info) = _rollout(env, jax.random.PRNGKey(7), _actions(
        zlib.crc32(label.encode()), T))
    steps = [{k: v[t] for k, v in info.items()} | dict(obs=obs[t], reward=rew[t], done=done[t])
             for t in range(T)]
    return env.sensor_groups, np.asarray(s0.obs), dict(s0.info), steps


def _host_run(label, obs_delay, action_delay, groups):
    ordered = delays.sensor_groups(groups)
    env = DelayedEnv(HostCounter(), _channel(delays.resolve(obs_delay)),
                     _channel(delays.resolve(action_delay)), record_delays=True,
                     sensor_groups=_sensors(ordered), seed=4)
    first, first_info = env.reset(seed=4)
    steps = []
    for a in _actions(zlib.crc32(label.encode()), T):
        o, r, term, trunc, info = env.step(np.array([a], np.float32))
        if term or trunc:
            o, new_info = env.reset()
            info = dict(info, sensor_ages=new_info["sensor_ages"])  # the state after the reset
        steps.append(dict(info, obs=o, reward=r, done=float(term or trunc)))
    return ordered, first, first_info, steps


@pytest.mark.parametrize("run", [_jax_run, _host_run], ids=["jax", "host"])
@pytest.mark.parametrize("label, obs_delay, action_delay, groups", CASES, ids=[c[0] for c in CASES])
def test_each_group_delivers_its_newest_arrived_packet_as_the_packet_model_does(
        run, label, obs_delay, action_delay, groups):
    ordered, first, first_info, steps = run(label, obs_delay, action_delay, groups)
    assert [g.start for g in ordered] == sorted(g.start for g in ordered)
    np.testing.assert_array_equal(first_info["sensor_ages"], [0] * len(ordered))
    actions = _actions(zlib.crc32(label.encode()), T)
    ref, model = ReferenceDelayedEnv(L), SensorModel(ordered)
    model.reset(list(first))
    ref.reset(float(first[2]))
    t_ep, episodes, env_total, agent_total, stale = 0, 0, 0.0, 0.0, 0
    for t, (a, got) in enumerate(zip(actions, steps)):
        r = ref.step(float(a), int(got["action_delay_sample"]), int(got["obs_delay_sample"]))
        model.step(t_ep, r["true_obs"], got["sensor_delay_samples"])
        where = f"{label} step {t}"
        np.testing.assert_array_equal(got["next_obs"], model.stitch(r["next_obs"]), err_msg=where)
        assert got["reward"] == r["reward"] and got["done"] == r["done"], where
        env_total += r["env_reward"]
        agent_total += got["reward"]
        stale += model.stitch(r["next_obs"]) != list(r["next_obs"])
        t_ep += 1
        if r["done"]:  # a new episode: every group holds its first observation
            assert agent_total == env_total, where  # the reward travels whole with the channel
            env_total = agent_total = 0.0
            episodes += 1
            np.testing.assert_array_equal(got["sensor_ages"], 0, err_msg=where)
            ref.reset(float(got["obs"][2]))
            model.reset(list(got["obs"]))
            t_ep = 0
        else:
            np.testing.assert_array_equal(got["obs"], model.stitch(r["obs"]), err_msg=where)
            assert got["obs_age"] == r["obs_age"], where
            np.testing.assert_array_equal(got["sensor_ages"], model.ages(t_ep - 1), err_msg=where)
    assert episodes >= 15, episodes
    assert stale > T // 10, stale  # the groups' components do differ from the channel's
    drawn = np.stack([s["sensor_delay_samples"] for s in steps])
    for i, g in enumerate(ordered):  # each group draws from its own delay's (marginal) PMF
        freq = np.bincount(drawn[:, i], minlength=g.delay.max_delay + 1) / T
        np.testing.assert_allclose(freq, g.delay.pmf, atol=0.07 if g.delay.name == "bursty_link"
                                   else 0.05, err_msg=g.name)


def test_a_markov_group_keeps_its_bursts_on_both_paths():
    """A bursty group's long delays come in runs (its link state runs on), not independently."""
    for run in (_jax_run, _host_run):
        _, _, _, steps = run("bursts", "fixed:0", None, ["u=1:2=bursty_link"])
        d = np.array([s["sensor_delay_samples"][0] for s in steps]) >= 5
        assert 0.6 < np.mean(d[1:][d[:-1]]) < 0.9, run.__name__


@pytest.mark.parametrize("groups, message", [
    (["a=0:2=fixed:1", "b=1:3=fixed:2"], "sensor groups 'a' (0:2) and 'b' (1:3) overlap"),
    (["a=0:4=fixed:1"], "sensor group 'a' (0:4) is out of range: the observation has 3 components"),
    (["a=2:2=fixed:1"], "the range 2:2 is empty"),
    (["a=0:1=fixed:1", "a=1:2=gamma"], "sensor group 'a' is given twice"),
    (["a=0:1=pmf:0.5,0.6"], "sensor group 'a': bad delay spec 'pmf:0.5,0.6'"),
    (["0:1=fixed:1"], "is not NAME=START:STOP=DELAY"),
])
def test_bad_groups_are_refused_naming_them_on_both_paths(groups, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        DelayWrapper(EpisodeWrapper(CounterEnv(), L, 1), sensor_delays=groups)
    with pytest.raises(ValueError, match=re.escape(message)):
        from dadac_envs import host

        host.delayed_env(HostCounter, sensor_delays=groups)


def test_groups_refuse_observation_loss_on_both_paths():
    with pytest.raises(ValueError, match="do not combine with obs_loss=0.1"):
        DelayWrapper(CounterEnv(), "gamma", obs_loss=0.1, sensor_delays=["a=0:1=fixed:1"])
    with pytest.raises(ValueError, match="do not combine with obs_loss"):
        DelayedEnv(HostCounter(), sensor_groups=[("a", 0, 1, np.ones(1))], obs_loss=0.1)
