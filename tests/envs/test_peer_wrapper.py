"""The host-side Gymnasium delay wrapper (dadac_envs.gymnasium_delay):
undelayed equivalence, fixed(k) shifts, reward conservation, episode ends,
reseeding, validation, vector envs, and step-by-step agreement of every
``info`` key with the JAX transform (dadac_envs.delay.DelayWrapper) fed the
same delay draws."""

from __future__ import annotations

import numpy as np
import pytest

import gymnasium as gym  # in the test extra: these tests run on every CI run

from dadac_envs.gymnasium_delay import DelayedEnv, as_pmf

THRESHOLD = 15.0  # the counter env terminates once x >= THRESHOLD


class CounterEnv(gym.Env):
    """x <- x + a[0]; obs = [x, steps]; reward = x; terminates at x >= threshold;
    truncated after ``limit`` steps. Integer actions keep every number exact."""

    def __init__(self, limit=20, threshold=THRESHOLD):
        self.limit, self.threshold = limit, threshold
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gym.spaces.Box(-3.0, 3.0, (1,), np.float32)
        self.steps_taken = 0  # total inner steps over the env's life

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.n = 0.0, 0
        return np.array([self.x, self.n], np.float32), {}

    def step(self, action):
        self.steps_taken += 1
        self.x += float(action[0])
        self.n += 1
        obs = np.array([self.x, self.n], np.float32)
        return obs, self.x, self.x >= self.threshold, self.n >= self.limit, {}


def _actions(seed, n, lo=-1, hi=3):
    return np.random.default_rng(seed).integers(lo, hi, (n, 1)).astype(np.float32)


def _rollout(env, actions, seed=0):
    """Steps through ``actions``, resetting on episode ends. Per step: obs (the
    delivered one, before any reset), reward, done, info."""
    obs0, _ = env.reset(seed=seed)
    out = dict(obs=[], reward=[], term=[], trunc=[], env_reward=[], obs_age=[], action_age=[],
               true_obs=[], reset_obs=[obs0])
    for a in actions:
        o, r, te, tr, info = env.step(a)
        out["obs"].append(np.array(o))
        out["reward"].append(r)
        out["term"].append(te)
        out["trunc"].append(tr)
        for k in ("env_reward", "obs_age", "action_age", "true_obs"):
            out[k].append(info[k])
        if te or tr:
            out["reset_obs"].append(env.reset()[0])
    return {k: np.asarray(v) for k, v in out.items()}


# ----------------------------------------------------------------- PMFs
def test_as_pmf_forms():
    np.testing.assert_array_equal(as_pmf(None), [1.0])
    np.testing.assert_array_equal(as_pmf(3), [0, 0, 0, 1.0])
    np.testing.assert_allclose(as_pmf([0.5, 0.5, 0.0]), [0.5, 0.5])  # trailing zero trimmed

    class D:
        pmf = np.array([0.0, 0.25, 0.75], np.float32)

    np.testing.assert_allclose(as_pmf(D()), [0, 0.25, 0.75])


@pytest.mark.parametrize("bad, needle", [
    ([], "non-empty"), ([[0.5, 0.5]], "1-D"), ([0.5, np.nan], "non-finite"),
    ([1.5, -0.5], "negative"), ([0.3, 0.3], "sums to"), (-1, ">= 0"), ("gamma", "dadac_jax"),
    (True, "None, an int"),
])
def test_as_pmf_rejects(bad, needle):
    with pytest.raises(ValueError, match=needle):
        as_pmf(bad)


def test_matches_dadac_delays_pmfs():
    delays = pytest.importorskip("dadac_jax.core.delays")
    for name in ("gamma", "double_gaussian", "uniform"):
        d = delays.get(name)
        env = DelayedEnv(CounterEnv(), obs_delay=d, action_delay=d.pmf)
        np.testing.assert_allclose(env.obs_delay_pmf, np.asarray(d.pmf), atol=1e-6)
        np.testing.assert_allclose(env.total_delay_pmf,
                                   np.asarray(delays.convolve(d, d).pmf), atol=1e-6)


def test_draws_follow_the_pmf():
    pmf = [0.1, 0.0, 0.6, 0.3]
    n = 20000
    env = DelayedEnv(CounterEnv(limit=10**9, threshold=np.inf), obs_delay=pmf, action_delay=pmf,
                     seed=0, record_delays=True)
    env.reset()
    d = np.array([[info["obs_delay_sample"], info["action_delay_sample"]]
                  for info in (env.step(np.zeros(1))[4] for _ in range(n))])
    for col in range(2):
        freq = np.bincount(d[:, col], minlength=4) / n
        np.testing.assert_allclose(freq, pmf, atol=0.015)
    assert np.mean(d[:, 0] == d[:, 1]) < 0.6  # the two streams draw independently


# ------------------------------------------------------ delivery rules
def test_fixed_zero_is_the_undelayed_env():
    acts = _actions(0, 120)
    plain = _rollout(DelayedEnv(CounterEnv()), acts)
    ref = CounterEnv()
    o, _ = ref.reset()
    for t, a in enumerate(acts):
        o, r, te, tr, _ = ref.step(a)
        np.testing.assert_array_equal(plain["obs"][t], o)
        assert plain["reward"][t] == r and plain["term"][t] == te
        assert plain["trunc"][t] == (tr and not te)
        assert plain["obs_age"][t] == 0 and plain["action_age"][t] == 0
        if te or tr:
            ref.reset()


@pytest.mark.parametrize("k", [1, 3, 7])
def test_fixed_obs_delay_shifts_by_k(k):
    T = 40
    acts = _actions(1, T)
    undelayed = _rollout(DelayedEnv(CounterEnv(limit=10**6, threshold=np.inf)), acts)
    d = _rollout(DelayedEnv(CounterEnv(limit=10**6, threshold=np.inf), obs_delay=k), acts)
    init = d["reset_obs"][0]
    for t in range(T):
        expect = undelayed["obs"][t - k] if t >= k else init
        np.testing.assert_array_equal(d["obs"][t], expect)
        expect_r = undelayed["reward"][t - k] if t >= k else 0.0
        assert d["reward"][t] == expect_r
        assert d["obs_age"][t] == (k if t >= k - 1 else t + 1)
    np.testing.assert_array_equal(d["true_obs"], undelayed["obs"])  # physics not delayed


@pytest.mark.parametrize("k", [1, 4])
def test_fixed_action_delay_shifts_actions_by_k(k):
    T = 40
    acts = _actions(2, T)
    shifted = np.concatenate([np.zeros((k, 1), np.float32), acts[:-k]])  # zeros first
    ref = _rollout(DelayedEnv(CounterEnv(limit=10**6, threshold=np.inf)), shifted)
    d = _rollout(DelayedEnv(CounterEnv(limit=10**6, threshold=np.inf), action_delay=k), acts)
    np.testing.assert_array_equal(d["obs"], ref["obs"])
    np.testing.assert_array_equal(d["reward"], ref["reward"])
    assert list(d["action_age"]) == [t + 1 if t < k else k for t in range(T)]


@pytest.mark.parametrize("obs_delay, action_delay", [
    ([0, .4, .3, .2, .1], None), (None, [.2, .2, .2, .2, .2]), ([.1, .2, .3, .4], [.5, 0, .5]),
])
def test_reward_conserved_and_episodes_end_after_the_sim(obs_delay, action_delay):
    acts = _actions(3, 600)
    env = DelayedEnv(CounterEnv(limit=20), obs_delay=obs_delay, action_delay=action_delay, seed=4)
    d = _rollout(env, acts)
    done = np.nonzero(d["term"] | d["trunc"])[0]
    assert len(done) >= 15 and d["term"].any() and d["trunc"].any()
    start = 0
    for e in done:
        ep = slice(start, e + 1)
        assert np.isclose(d["reward"][ep].sum(), d["env_reward"][ep].sum())
        # Physics ran until the simulator's own end, then froze: same state, reward 0.
        true = d["true_obs"][ep]
        n_live = int(true[-1, 1])
        assert true[-1, 0] >= THRESHOLD or n_live == 20
        np.testing.assert_array_equal(true[:n_live, 1], np.arange(1, n_live + 1))
        assert (true[n_live - 1:] == true[-1]).all() and (d["env_reward"][ep][n_live:] == 0).all()
        # The agent's episode ends with the simulator's final observation.
        np.testing.assert_array_equal(d["obs"][e], true[-1])
        start = e + 1


def test_end_delivered_k_steps_late_and_physics_frozen():
    k = 3
    inner = CounterEnv(limit=5, threshold=np.inf)
    env = DelayedEnv(inner, obs_delay=k)
    env.reset()
    flags = []
    for _ in range(5 + k):
        _, r, te, tr, info = env.step(np.ones(1, np.float32))
        flags.append(tr)
    assert flags == [False] * (4 + k) + [True]  # truncated at t = 4, seen at t = 4 + k
    assert inner.steps_taken == 5  # frozen: the inner env was not stepped again
    assert info["env_reward"] == 0.0 and r == 5.0  # the last live reward arrives with the flag


def test_no_leakage_across_episodes_and_reseeding():
    env = DelayedEnv(CounterEnv(limit=8), obs_delay=[0, .3, .3, .4], action_delay=[.5, .5],
                     seed=7, record_delays=True)
    obs, info = env.reset()
    assert info["obs_age"] == 0 and info["action_age"] == 0
    np.testing.assert_array_equal(obs, [0, 0])
    ends = 0
    for _ in range(100):
        _, _, te, tr, _ = env.step(np.full(1, 2.0, np.float32))
        if te or tr:
            ends += 1
            obs, info = env.reset()
            np.testing.assert_array_equal(obs, [0, 0])
            assert info["obs_age"] == 0 and info["action_age"] == 0
            assert env._applied_sent == -1 and (np.asarray(env._applied) == 0).all()
            assert env._held_sent == -1 and not env._frozen
            assert max(env._obs_sent) == -1 and max(env._act_sent) == -1
            # The first action of the new episode is not applied early.
            env.step(np.full(1, 1.0, np.float32))
    assert ends >= 5
    acts = _actions(5, 50)
    a, b = (_rollout(DelayedEnv(CounterEnv(), obs_delay=[.2] * 5, seed=s), acts, seed=11)
            for s in (0, 1))
    c = _rollout(DelayedEnv(CounterEnv(), obs_delay=[.2] * 5, seed=2), acts, seed=11)
    np.testing.assert_array_equal(a["obs"], b["obs"])  # reset(seed=...) reseeds the delays
    np.testing.assert_array_equal(a["obs"], c["obs"])
    d = _rollout(DelayedEnv(CounterEnv(), obs_delay=[.2] * 5, seed=2), acts, seed=12)
    assert not np.array_equal(a["obs_age"], d["obs_age"])


def test_delay_source_is_validated_and_step_needs_reset():
    env = DelayedEnv(CounterEnv(), obs_delay=2, delay_source=lambda: (0, 3))
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros(1))
    env.reset()
    with pytest.raises(ValueError, match="delay_source"):
        env.step(np.zeros(1))
    with pytest.raises(TypeError, match="Box"):
        DelayedEnv(gym.make("CartPole-v1"))


def test_vector_envs():
    from functools import partial

    def make(seed):
        return DelayedEnv(CounterEnv(limit=10), obs_delay=[0, .5, .5], seed=seed)

    vec = gym.vector.SyncVectorEnv([partial(make, i) for i in range(3)])
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (3, 2)
    total = 0.0
    for _ in range(60):
        obs, r, te, tr, info = vec.step(np.ones((3, 1), np.float32))
        total += float(np.sum(r))
        assert obs.shape == (3, 2) and info["obs_age"].shape == (3,)
    assert total > 0
    vec.close()


# ------------------------------------------------ agreement with the JAX transform
def test_agrees_with_the_jax_transform_step_by_step():
    jax = pytest.importorskip("jax")
    jnp = jax.numpy
    from dadac_envs.interface import Env, EpisodeWrapper, State

    from dadac_jax.core import delays
    from dadac_envs.delay import STEP_INFO_KEYS, DelayWrapper

    class CounterBrax(Env):
        def reset(self, rng):
            z = jnp.zeros((), jnp.float32)
            return State(pipeline_state=jnp.zeros(2), obs=jnp.zeros(2), reward=z, done=z,
                         metrics={}, info={})

        def step(self, state, action):
            x = state.pipeline_state[0] + action[0]
            n = state.pipeline_state[1] + 1
            ps = jnp.stack([x, n])
            return state.replace(pipeline_state=ps, obs=ps, reward=x,
                                 done=(x >= THRESHOLD).astype(jnp.float32))

        @property
        def observation_size(self):
            return 2

        @property
        def action_size(self):
            return 1

        @property
        def backend(self):
            return "jax"

    L, T, H = 20, 400, 3
    obs_d, act_d = delays.get("double_gaussian"), delays.get("gamma")
    jenv = DelayWrapper(EpisodeWrapper(CounterBrax(), L, 1), obs_delay=obs_d, action_delay=act_d,
                        record_delays=True, action_history=H, packet_ages=True)
    acts = _actions(6, T)

    def body(s, a):
        s = jenv.step(s, a)
        return s, (s.obs, s.reward, s.done, s.info)

    s0 = jenv.reset(jax.random.PRNGKey(3))
    _, out = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(s0, jnp.asarray(acts))
    j_obs, j_rew, j_done, j_info = jax.tree.map(np.asarray, out)
    j_da, j_do = j_info["action_delay_sample"], j_info["obs_delay_sample"]
    assert len(set(j_do.tolist())) > 5 and len(set(j_da.tolist())) > 3

    draws = iter(zip(j_da.tolist(), j_do.tolist()))
    penv = DelayedEnv(CounterEnv(limit=L), obs_delay=obs_d.pmf, action_delay=act_d.pmf,
                      delay_source=lambda: next(draws), action_history=H, record_delays=True,
                      packet_ages=True)
    obs, info = penv.reset()
    np.testing.assert_array_equal(obs, np.asarray(s0.obs))
    assert set(info) == set(s0.info)  # the same contract, key for key
    for k, v in s0.info.items():
        np.testing.assert_allclose(np.asarray(info[k], np.float64), np.asarray(v), err_msg=k)
    ends = 0
    for t in range(T):
        o, r, te, tr, info = penv.step(acts[t])
        np.testing.assert_array_equal(o, j_info["next_obs"][t], err_msg=f"step {t}")
        assert r == pytest.approx(float(j_rew[t]), abs=1e-4), t
        assert (te, tr) == (bool(j_info["terminated"][t]), bool(j_info["truncated"][t])), t
        assert bool(j_done[t]) == (te or tr), t
        step_info = info  # the step's own keys, before the reset
        if te or tr:
            ends += 1
            o, info = penv.reset()
        np.testing.assert_array_equal(o, j_obs[t])
        # each key from where the transform's auto-reset takes it: a step key from the
        # step, a state key from the state after it (the new episode's, after a reset)
        for k in j_info:
            got = step_info[k] if k in STEP_INFO_KEYS else info[k]
            np.testing.assert_allclose(np.asarray(got, np.float64), j_info[k][t], atol=1e-4,
                                       err_msg=f"{k} at step {t}")
    assert ends >= 8
