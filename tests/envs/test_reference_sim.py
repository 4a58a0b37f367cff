"""The delay transform against a plain-Python reference of docs/design.md section 3.

The reference below (lists of packets, no JAX) implements the delivery rules
literally: packets carry the cumulative reward, the agent's reward is the
difference of delivered cumulative rewards, etc. It is fed the delays the JAX
env drew (``record_delays=True``) and must agree exactly, step by step, on the
delivered observation, reward, done flag, ages and flags.

The simulator is a tiny deterministic env whose observation identifies the
packet: ``[sim step n, applied action u, episode id r0]``, reward ``u``
(integers, so float32 sums are exact), terminates when ``u == 7``. Each
packet also carries the send step of the action that produced it (the
packet ages DCAC reads).
"""

from __future__ import annotations

import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers.training import AutoResetWrapper
from brax.envs.wrappers.training import EpisodeWrapper as BraxEpisodeWrapper

from dadac_jax.core import delays
from dadac_envs.delay import DelayWrapper
from dadac_envs.interface import Env, EpisodeWrapper, State

TERM_ACTION = 7.0


class CounterEnv(Env):
    """obs = [steps taken, applied action, episode id]; reward = action."""

    def reset(self, rng):
        r0 = jax.random.randint(rng, (), 0, 1_000_000).astype(jnp.float32)
        z = jnp.zeros((), jnp.float32)
        return State(pipeline_state=jnp.stack([z, z, r0]), obs=jnp.stack([z, z, r0]), reward=z,
                     done=z, metrics={}, info={})

    def step(self, state, action):
        u = jnp.asarray(action, jnp.float32)[0]
        p = state.pipeline_state
        new = jnp.stack([p[0] + 1, u, p[2]])
        return state.replace(pipeline_state=new, obs=new, reward=u,
                             done=(u == TERM_ACTION).astype(jnp.float32))

    observation_size = 3
    action_size = 1
    backend = "jax"


class ReferenceDelayedEnv:
    """docs/design.md section 3, literally, in plain Python."""

    def __init__(self, episode_length: int):
        self.L = episode_length

    def reset(self, r0: float):
        self.sim = [0.0, 0.0, float(r0)]  # n, u, r0
        self.t = 0
        self.frozen = False
        self.cum = 0.0
        self.action_packets = []           # (sent, arrive, action)
        self.applied, self.applied_sent = 0.0, -1
        self.obs_packets = []              # dicts
        self.producer = -1                 # send step of the action behind self.sim
        self.held = dict(sent=-1, obs=list(self.sim), cum=0.0, term=False, trunc=False,
                         act_sent=-1)
        return list(self.sim)

    def step(self, a: float, d_a: int, d_o: int) -> dict:
        t = self.t
        # 1-2: the action packet; the simulator applies the newest arrived action.
        self.action_packets.append((t, t + d_a, a))
        arrived = [p for p in self.action_packets if p[1] <= t]
        self.action_packets = [p for p in self.action_packets if p[1] > t]
        action_arrivals = [p[1] - p[0] for p in arrived]  # the delays of all arrivals
        for sent, _, act in arrived:
            if sent > self.applied_sent:        # older arrivals are dropped
                self.applied, self.applied_sent = act, sent
        # 3: physics, frozen once done.
        stepped = not self.frozen
        if stepped:
            u = self.applied
            self.producer = self.applied_sent
            self.sim = [self.sim[0] + 1, u, self.sim[2]]
            env_reward = u
            term = u == TERM_ACTION
            trunc = (self.sim[0] >= self.L) and not term
            self.term, self.trunc = term, trunc
            self.frozen = term or trunc
        else:
            env_reward = 0.0
        self.cum += env_reward
        # 4: observation packet (a copy of the final one while frozen).
        self.obs_packets.append(dict(sent=t, arrive=t + d_o, obs=list(self.sim), cum=self.cum,
                                     term=self.term, trunc=self.trunc, act_sent=self.producer))
        # 5: the agent keeps the newest arrived packet.
        arrived = [p for p in self.obs_packets if p["arrive"] <= t]
        self.obs_packets = [p for p in self.obs_packets if p["arrive"] > t]
        obs_arrivals = [p["arrive"] - p["sent"] for p in arrived]
        reward = 0.0
        if arrived:
            newest = max(arrived, key=lambda p: p["sent"])
            if newest["sent"] > self.held["sent"]:
                reward = newest["cum"] - self.held["cum"]
                self.held = newest
        done = self.held["term"] or self.held["trunc"]
        out = dict(obs=list(self.held["obs"]), reward=reward, done=float(done),
                   obs_age=t - self.held["sent"], action_age=t - self.applied_sent,
                   env_reward=env_reward, env_terminated=float(self.term),
                   env_truncated=float(self.trunc), env_stepped=float(stepped),
                   terminated=float(self.held["term"]),
                   truncated=float(self.held["trunc"]), true_obs=list(self.sim),
                   next_obs=list(self.held["obs"]), next_true_obs=list(self.sim),
                   obs_arrivals=obs_arrivals, action_arrivals=action_arrivals,
                   obs_action_age=self.held["sent"] - self.held["act_sent"])
        self.t += 1
        return out


def _make(obs_delay, action_delay, episode_length, sim_reset="fresh", history=0):
    sim = EpisodeWrapper(CounterEnv(), episode_length, 1)
    return DelayWrapper(sim, obs_delay, action_delay, action_history=history, auto_reset=True,
                        sim_reset=sim_reset, record_delays=True, packet_ages=True)


def _actions(seed, n):
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 7, size=n).astype(np.float32)
    a[rng.random(n) < 0.04] = TERM_ACTION
    return a


def _rollout(env, key, actions):
    def body(s, a):
        s = env.step(s, a[None])
        return s, (s.obs, s.reward, s.done, s.info)

    s0 = env.reset(key)
    _, out = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(s0, jnp.asarray(actions))
    return s0, jax.tree.map(np.asarray, out)


CASES = [
    ("obs_only_gamma", "gamma", None),
    ("obs_only_custom", [0.3, 0.0, 0.2, 0.5], None),
    ("action_only_uniform", None, "uniform:0:3"),
    ("action_only_gamma", None, "gamma"),
    ("both", "uniform:0:4", [0.5, 0.1, 0.0, 0.4]),
    ("both_double_gaussian", "double_gaussian", "gamma"),
    ("both_markov", "bursty_link", "markov:fixed:0/uniform:1:3@0.9,0.1/0.3,0.7"),
    ("none", None, None),
]


CASES = [c + ("fresh",) for c in CASES] + [
    ("both_cached", "uniform:0:4", [0.5, 0.1, 0.0, 0.4], "cached"),
    ("obs_only_cached", "double_gaussian", None, "cached"),
]


@pytest.mark.parametrize("label, obs_delay, action_delay, sim_reset", CASES,
                         ids=[c[0] for c in CASES])
def test_matches_reference(label, obs_delay, action_delay, sim_reset):
    T, L = 400, 17
    env = _make(obs_delay, action_delay, L, sim_reset, history=3)
    actions = _actions(zlib.crc32(label.encode()), T)
    s0, (obs, rew, done, info) = _rollout(env, jax.random.PRNGKey(11), actions)
    ref = ReferenceDelayedEnv(L)
    np.testing.assert_array_equal(ref.reset(float(s0.obs[2])), np.asarray(s0.obs))
    episodes, hist = 0, [0.0] * 3
    for t in range(T):
        r = ref.step(float(actions[t]), int(info["action_delay_sample"][t]),
                     int(info["obs_delay_sample"][t]))
        hist = hist[1:] + [float(actions[t])]
        where = f"{label} step {t}"
        np.testing.assert_array_equal(info["next_obs"][t], r["next_obs"], err_msg=where)
        np.testing.assert_array_equal(info["next_true_obs"][t], r["next_true_obs"], err_msg=where)
        np.testing.assert_array_equal(info["next_action_history"][t][:, 0], hist, err_msg=where)
        assert rew[t] == r["reward"], where
        assert done[t] == r["done"], where
        # the packet's ages before any reset: the producing action is a_{t - age - action age}
        assert info["next_obs_age"][t] == r["obs_age"], where
        assert info["next_obs_action_age"][t] == r["obs_action_age"], where
        for k in ("env_reward", "env_terminated", "env_truncated", "env_stepped", "terminated",
                  "truncated"):
            assert info[k][t] == r[k], (where, k)
        for k in ("obs_arrivals", "action_arrivals"):  # every arrival, by delay, before the reset
            expect = np.bincount(r[k], minlength=info[k].shape[1]) if r[k] else 0
            np.testing.assert_array_equal(info[k][t], expect, err_msg=f"{where} {k}")
        if r["done"]:
            episodes += 1
            # The returned state already holds the new episode.
            r0 = float(obs[t][2]) if sim_reset == "fresh" else float(s0.obs[2])
            np.testing.assert_array_equal(obs[t], ref.reset(r0), err_msg=where)
            assert info["obs_age"][t] == 0 and info["action_age"][t] == 0, where
            assert info["obs_action_age"][t] == 0, where
            np.testing.assert_array_equal(info["true_obs"][t], obs[t])
            np.testing.assert_array_equal(info["action_history"][t], 0.0)
            hist = [0.0] * 3
        else:
            np.testing.assert_array_equal(obs[t], r["obs"], err_msg=where)
            np.testing.assert_array_equal(info["true_obs"][t], r["true_obs"], err_msg=where)
            assert info["obs_age"][t] == r["obs_age"], where
            assert info["action_age"][t] == r["action_age"], where
            assert info["obs_action_age"][t] == r["obs_action_age"], where
            np.testing.assert_array_equal(info["action_history"][t][:, 0], hist, err_msg=where)
    assert episodes >= 10, episodes
    np.testing.assert_array_equal(s0.info["obs_arrivals"], 0)
    np.testing.assert_array_equal(s0.info["action_arrivals"], 0)
    # Both kinds of episode end were exercised.
    assert info["terminated"].sum() > 0 and info["truncated"].sum() > 0
    if obs_delay is not None:  # frozen steps (the final packet still in flight) happened
        assert (info["env_stepped"] == 0).sum() > 0


def test_fresh_reset_draws_new_episodes_cached_repeats():
    T, L = 200, 9
    actions = np.zeros(T, np.float32)
    for mode in ("fresh", "cached"):
        env = _make("gamma", None, L, mode)
        s0, (obs, _, done, _) = _rollout(env, jax.random.PRNGKey(0), actions)
        ids = set(obs[done > 0][:, 2].tolist()) | {float(s0.obs[2])}
        if mode == "fresh":
            assert len(ids) > 5
        else:
            assert ids == {float(s0.obs[2])}


def test_reward_is_conserved_per_episode_counter():
    env = _make("double_gaussian", "uniform:0:5", 23)
    _, (_, rew, done, info) = _rollout(env, jax.random.PRNGKey(5), _actions(3, 600))
    ends = np.nonzero(done)[0]
    start = 0
    for e in ends:
        assert rew[start:e + 1].sum() == info["env_reward"][start:e + 1].sum()
        start = e + 1
    assert len(ends) > 10


def test_fixed_zero_is_the_undelayed_env_bitwise():
    T, L, key = 300, 13, jax.random.PRNGKey(9)
    env = _make("fixed:0", delays.fixed(0), L, "cached")
    actions = _actions(1, T)
    _, (obs, rew, done, info) = _rollout(env, key, actions)
    raw = AutoResetWrapper(BraxEpisodeWrapper(CounterEnv(), L, 1))

    def body(s, a):
        s = raw.step(s, a[None])
        return s, (s.obs, s.reward, s.done)

    s0 = raw.reset(jax.random.split(key)[0])
    _, (uo, ur, ud) = jax.lax.scan(body, s0, jnp.asarray(actions))
    np.testing.assert_array_equal(obs, uo)
    np.testing.assert_array_equal(rew, ur)
    np.testing.assert_array_equal(done, ud)
    assert done.sum() > 10
    np.testing.assert_array_equal(info["obs_age"], 0)
    np.testing.assert_array_equal(info["action_age"], 0)
