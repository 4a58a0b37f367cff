"""The delayed env on pendulum: undelayed equivalence, shifts, conservation,
episode isolation, keys, vmap, dtypes/compile-once, API and input errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers.training import AutoResetWrapper, EpisodeWrapper

import envs
from dadac_jax import delays
from envs.delay import PAYLOAD_FIELDS, DelayWrapper, canonicalize
from envs.pendulum import Pendulum

BASE_INFO = {"obs_age", "action_age", "true_obs", "env_reward", "env_terminated", "env_truncated",
             "env_stepped", "terminated", "truncated",
             "next_obs", "next_true_obs"}


# Different XLA programs may round the same float maths differently in the
# last bit; bit-exact comparisons use one program or the integer test env.
CLOSE = dict(rtol=1e-5, atol=1e-5)


def _actions(seed, n, size=1):
    return jnp.asarray(np.random.default_rng(seed).uniform(-1, 1, (n, size)), jnp.float32)


def _scan(env, state, actions):
    def body(s, a):
        s = env.step(s, a)
        return s, s

    return jax.jit(lambda s, a: jax.lax.scan(body, s, a))(state, actions)


def _signature(tree):
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, [(x.shape, x.dtype, bool(getattr(x, "weak_type", False))) for x in leaves]


# ----------------------------------------------------------------- pendulum
def _np_pendulum_step(th, thdot, a):
    u = np.clip(2.0 * a, -2.0, 2.0)
    norm = ((th + np.pi) % (2 * np.pi)) - np.pi
    cost = norm**2 + 0.1 * thdot**2 + 0.001 * u**2
    nthdot = np.clip(thdot + (3 * 10.0 / 2 * np.sin(th) + 3.0 * u) * 0.05, -8, 8)
    nth = th + nthdot * 0.05
    return nth, nthdot, -cost


def test_pendulum_matches_gymnasium_equations():
    env = Pendulum()
    assert (env.observation_size, env.action_size, env.backend) == (3, 1, "jax")
    s = env.reset(jax.random.PRNGKey(0))
    th, thdot = (float(x) for x in s.pipeline_state)
    np.testing.assert_allclose(s.obs, [np.cos(th), np.sin(th), thdot], rtol=1e-6)
    step = jax.jit(env.step)
    acts = np.asarray(_actions(1, 60))[:, 0] * 1.5  # also beyond [-1, 1]: clipped
    for a in acts:
        s = step(s, jnp.array([a], jnp.float32))
        nth, nthdot, r = _np_pendulum_step(th, thdot, float(a))
        np.testing.assert_allclose(s.pipeline_state, [nth, nthdot], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(s.obs, [np.cos(nth), np.sin(nth), nthdot], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(float(s.reward), r, rtol=1e-4, atol=1e-4)
        assert float(s.done) == 0.0
        th, thdot = (float(x) for x in s.pipeline_state)  # follow the float32 trajectory


def test_pendulum_reset_ranges():
    s = jax.vmap(Pendulum().reset)(jax.random.split(jax.random.PRNGKey(0), 2000))
    th, thdot = np.asarray(s.pipeline_state).T
    assert th.min() >= -np.pi and th.max() <= np.pi and th.min() < -3 and th.max() > 3
    assert thdot.min() >= -1 and thdot.max() <= 1 and thdot.min() < -0.99 and thdot.max() > 0.99


def test_pendulum_compiles_once():
    env = Pendulum()
    s = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    s1 = step(s, jnp.ones(1))
    assert _signature(s) == _signature(s1)
    for _ in range(3):
        s1 = step(s1, jnp.ones(1))
    assert step._cache_size() == 1


# ----------------------------------------------------- delayed env: basics
def test_make_api_and_info_keys():
    env = envs.make("pendulum", obs_delay="gamma", action_delay="fixed:2", action_history=4)
    assert isinstance(env, DelayWrapper)
    assert env.observation_size == 3 and env.action_size == 1 and env.backend == "jax"
    assert env.episode_length == 200 and env.action_history == 4
    assert env.obs_delay == delays.get("gamma") and env.action_delay == delays.fixed(2)
    assert env.total_delay == delays.convolve(delays.get("gamma"), delays.fixed(2))
    assert env.auto_reset and env.sim_reset == "fresh"
    s = env.reset(jax.random.PRNGKey(0))
    assert set(s.info) == BASE_INFO | {"action_history", "next_action_history"}
    s2 = jax.jit(env.step)(s, jnp.zeros(1))
    assert set(s2.info) == set(s.info)
    assert s2.info["action_history"].shape == (4, 1)
    for k in ("obs_age", "action_age"):
        assert s2.info[k].dtype == jnp.int32
    for k in BASE_INFO - {"obs_age", "action_age"}:
        assert s2.info[k].dtype == jnp.float32
    assert s2.done.dtype == jnp.float32 and s2.reward.dtype == jnp.float32
    assert set(envs.make("pendulum").reset(jax.random.PRNGKey(0)).info) == BASE_INFO
    assert envs.make("pendulum", episode_length=50).episode_length == 50
    assert set(envs.names()) >= {"humanoid", "ant", "halfcheetah", "hopper", "walker2d", "reacher",
                                 "pendulum"}


def test_reset_delivers_initial_obs_at_once():
    env = envs.make("pendulum", obs_delay="fixed:4")
    s = env.reset(jax.random.PRNGKey(3))
    np.testing.assert_array_equal(s.obs, s.info["true_obs"])
    assert int(s.info["obs_age"]) == 0 and int(s.info["action_age"]) == 0
    assert float(s.reward) == 0 and float(s.done) == 0


@pytest.mark.parametrize("obs_delay, action_delay", [(None, None), ("gamma", "uniform:0:3")])
def test_compiles_once_and_reset_step_signatures_match(obs_delay, action_delay):
    env = envs.make("pendulum", obs_delay=obs_delay, action_delay=action_delay, action_history=2)
    s = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    s1 = step(s, jnp.ones(1))
    assert _signature(s) == _signature(s1)
    for _ in range(3):
        s1 = step(s1, jnp.ones(1))
    assert step._cache_size() == 1
    # Also when fed a jitted reset's output and under vmap.
    vstep = jax.jit(jax.vmap(env.step))
    sv = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), 3))
    for _ in range(3):
        sv = vstep(sv, jnp.zeros((3, 1)))
    assert vstep._cache_size() == 1


def test_canonicalize_removes_weak_types():
    tree = {"a": jnp.where(True, 0.0, 1.0), "b": 3, "c": jnp.zeros(2, jnp.int32), "d": 2.0}
    out = jax.jit(canonicalize)(tree)
    assert [(x.dtype, x.weak_type) for x in jax.tree.leaves(out)] == [
        (jnp.float32, False), (jnp.int32, False), (jnp.int32, False), (jnp.float32, False)]


def test_typed_key_reset():
    env = envs.make("pendulum", obs_delay="gamma")
    a = env.reset(jax.random.PRNGKey(4))
    b = env.reset(jax.random.wrap_key_data(jax.random.PRNGKey(4)))
    jax.tree.map(np.testing.assert_array_equal, a, b)


# ------------------------------------------------ exactness vs. undelayed
def test_fixed_zero_reproduces_undelayed_env():
    T, key = 450, jax.random.PRNGKey(7)
    env = envs.make("pendulum", obs_delay="fixed:0", action_delay=delays.fixed(0),
                    sim_reset="cached")
    raw = AutoResetWrapper(EpisodeWrapper(Pendulum(), 200, 1))
    acts = _actions(0, T)
    _, d = _scan(env, env.reset(key), acts)
    r0 = canonicalize(raw.reset(jax.random.split(key)[0]))
    _, u = _scan(raw, r0, acts)
    # Two different XLA programs: float results may differ in the last bit
    # (fusion/FMA); the exact, bitwise version is in test_reference_sim.py.
    np.testing.assert_allclose(d.obs, u.obs, **CLOSE)
    np.testing.assert_allclose(d.reward, u.reward, **CLOSE)
    np.testing.assert_array_equal(d.done, u.done)
    np.testing.assert_array_equal(d.info["env_reward"], d.reward)
    np.testing.assert_array_equal(d.info["obs_age"], 0)
    np.testing.assert_array_equal(d.info["action_age"], 0)
    np.testing.assert_array_equal(np.nonzero(np.asarray(d.done))[0], [199, 399])
    np.testing.assert_array_equal(d.info["truncated"], d.done)
    np.testing.assert_array_equal(d.info["terminated"], 0.0)


@pytest.mark.parametrize("k", [1, 3, 6])
def test_fixed_obs_delay_shifts_by_k(k):
    T, key = 120, jax.random.PRNGKey(k)
    env0 = envs.make("pendulum")
    envk = envs.make("pendulum", obs_delay=f"fixed:{k}")
    acts = _actions(k, T)
    s0 = env0.reset(key)
    _, u = _scan(env0, s0, acts)
    _, d = _scan(envk, envk.reset(key), acts)
    # Same simulator trajectory (the delay does not change physics here).
    np.testing.assert_allclose(d.info["true_obs"], u.obs, **CLOSE)
    np.testing.assert_allclose(d.obs[k:], u.obs[:-k], **CLOSE)
    np.testing.assert_array_equal(d.obs[k:], d.info["true_obs"][:-k])  # same program: exact
    np.testing.assert_array_equal(d.obs[:k], np.broadcast_to(s0.obs, (k, 3)))
    np.testing.assert_allclose(d.reward[k:], u.reward[:-k], **CLOSE)
    np.testing.assert_array_equal(d.reward[k:], d.info["env_reward"][:-k])
    np.testing.assert_array_equal(d.reward[:k], 0.0)
    t = np.arange(T)
    np.testing.assert_array_equal(d.info["obs_age"], np.minimum(t + 1, k))


@pytest.mark.parametrize("k", [1, 4])
def test_fixed_action_delay_shifts_actions_by_k(k):
    T, key = 80, jax.random.PRNGKey(10 + k)
    env0 = envs.make("pendulum")
    envk = envs.make("pendulum", action_delay=f"fixed:{k}")
    acts = _actions(k, T)
    shifted = jnp.concatenate([jnp.zeros((k, 1)), acts[:-k]])
    _, u = _scan(env0, env0.reset(key), shifted)
    _, d = _scan(envk, envk.reset(key), acts)
    np.testing.assert_allclose(d.obs, u.obs, **CLOSE)
    np.testing.assert_allclose(d.reward, u.reward, **CLOSE)
    np.testing.assert_array_equal(d.info["action_age"], np.minimum(np.arange(T) + 1, k))


# ----------------------------------------------------------- conservation
@pytest.mark.parametrize("obs_delay, action_delay", [
    ("double_gaussian", None), (None, "gamma"), ("gamma", "uniform"), ([0.2, 0.0, 0.0, 0.8], "fixed:2")])
def test_reward_conserved_over_episodes(obs_delay, action_delay):
    n, T, L = 6, 400, 37
    env = envs.make("pendulum", obs_delay=obs_delay, action_delay=action_delay, episode_length=L)
    s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(2), n))
    acts = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (T, n, 1)), jnp.float32)

    def body(s, a):
        s = jax.vmap(env.step)(s, a)
        return s, (s.reward, s.done, s.info["env_reward"])

    _, (rew, done, env_rew) = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(s, acts)
    rew, done, env_rew = (np.asarray(x, np.float64) for x in (rew, done, env_rew))
    total = 0
    for i in range(n):
        start = 0
        for e in np.nonzero(done[:, i])[0]:
            np.testing.assert_allclose(rew[start:e + 1, i].sum(), env_rew[start:e + 1, i].sum(),
                                       rtol=1e-5, atol=1e-3)
            # Each episode's physics lasts exactly L env steps (no termination).
            assert np.count_nonzero(env_rew[start:e + 1, i]) == L
            start, total = e + 1, total + 1
    assert total >= n * (T // (L + 10))


# ----------------------------------------------------- episode isolation
def test_no_leakage_across_episodes():
    env = envs.make("pendulum", obs_delay="double_gaussian", action_delay="gamma",
                    episode_length=12, action_history=3)
    s = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    seen = 0
    for t in range(120):
        prev_key = s.delay.key
        s = step(s, jnp.full((1,), 0.5))
        if float(s.done):
            seen += 1
            q = s.delay
            sim = env._sim_state(s.pipeline_state, q)
            clean = env._init_queues(sim, q.key, q.sim_init)
            # Every slot is marked empty and all counters are reset; packet
            # payload rows of empty slots are not cleared (unreachable).
            meta = {f: None for f in PAYLOAD_FIELDS}
            jax.tree.map(np.testing.assert_array_equal, q.replace(**meta), clean.replace(**meta))
            assert int(q.t) == 0 and int(q.held_sent) == -1
            assert int(s.info["obs_age"]) == 0 and int(s.info["action_age"]) == 0
            np.testing.assert_array_equal(s.info["action_history"], 0.0)
            np.testing.assert_array_equal(s.obs, s.info["true_obs"])
            assert float(sim.info["steps"]) == 0
            # The pre-reset values are there for the transition.
            assert s.info["next_action_history"][-1, 0] == 0.5
            assert not np.array_equal(s.info["next_obs"], s.obs)
            # The key kept advancing: delay draws are not reused.
            assert not np.array_equal(q.key, prev_key)
            # A fully clean state (payload zeroed too) with this key behaves
            # identically from here on: nothing of the old episode is reachable.
            c = s.replace(delay=clean)
            for _ in range(15):
                s2, c = step(s, jnp.full((1,), -0.3)), step(c, jnp.full((1,), -0.3))
                strip = lambda x: x.replace(delay=x.delay.replace(**meta))
                jax.tree.map(np.testing.assert_array_equal, strip(s2), strip(c))
                s = s2
    assert seen >= 3


def test_no_auto_reset_holds_the_end():
    env = envs.make("pendulum", obs_delay="fixed:2", episode_length=5, auto_reset=False)
    s = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    dones = []
    for _ in range(10):
        s = step(s, jnp.zeros(1))
        dones.append(float(s.done))
    # Truncated at sim step 5 (t = 4), delivered 2 steps later, then held.
    assert dones == [0] * 6 + [1] * 4
    assert float(s.info["truncated"]) == 1 and float(s.reward) == 0


def test_action_history_contents():
    env = envs.make("pendulum", action_history=3)
    s = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    np.testing.assert_array_equal(s.info["action_history"], np.zeros((3, 1)))
    for t in range(5):
        s = step(s, jnp.array([0.1 * (t + 1)]))
        expect = [0.1 * (i + 1) if i >= 0 else 0.0 for i in range(t - 2, t + 1)]
        np.testing.assert_allclose(s.info["action_history"][:, 0], expect, rtol=1e-6)
        np.testing.assert_array_equal(s.info["next_action_history"], s.info["action_history"])
        np.testing.assert_array_equal(s.info["next_obs"], s.obs)


# ------------------------------------------------------------ keys, vmap
def test_identical_keys_identical_runs_different_keys_differ():
    env = envs.make("pendulum", obs_delay="gamma", action_delay="uniform:0:3", record_delays=True)
    acts = _actions(0, 100)
    _, a = _scan(env, env.reset(jax.random.PRNGKey(1)), acts)
    _, b = _scan(env, env.reset(jax.random.PRNGKey(1)), acts)
    _, c = _scan(env, env.reset(jax.random.PRNGKey(2)), acts)
    jax.tree.map(np.testing.assert_array_equal, a, b)
    assert not np.array_equal(a.info["obs_delay_sample"], c.info["obs_delay_sample"])


def test_vmapped_envs_draw_independent_delays():
    n, T = 64, 200
    env = envs.make("pendulum", obs_delay="double_gaussian", action_delay="gamma",
                    record_delays=True)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    s = jax.vmap(env.reset)(keys)
    acts = jnp.zeros((T, n, 1))

    def body(s, a):
        s = jax.vmap(env.step)(s, a)
        return s, (s.info["obs_delay_sample"], s.info["action_delay_sample"], s.obs)

    _, (do, da, obs) = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(s, acts)
    do, da = np.asarray(do), np.asarray(da)
    # Different envs draw different sequences; frequencies match the PMFs.
    assert len({tuple(do[:, i]) for i in range(n)}) == n
    for d, dist in ((do, env.obs_delay), (da, env.action_delay)):
        p = np.asarray(dist.pmf, np.float64)
        freq = np.bincount(d.ravel(), minlength=p.size)[:p.size] / d.size
        assert np.all(np.abs(freq - p) < 5 * np.sqrt(p * (1 - p) / d.size) + 1e-9)
        assert d.max() <= dist.max_delay
    # Obs and action delays of one env are not the same draws.
    assert np.corrcoef(do.ravel(), da.ravel())[0, 1] < 0.05
    # A vmapped env equals the same env run alone.
    _, single = _scan(env, env.reset(keys[5]), acts[:, 5])
    np.testing.assert_allclose(np.asarray(obs)[:, 5], single.obs, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(do[:, 5], single.info["obs_delay_sample"])


# ------------------------------------------------------------- bad input
@pytest.mark.parametrize("kwargs, needle", [
    (dict(name="pendulumm"), "'pendulumm'"),
    (dict(name="pendulum", episode_length=0), "0"),
    (dict(name="pendulum", episode_length=-3), "-3"),
    (dict(name="pendulum", episode_length=2.5), "2.5"),
    (dict(name="pendulum", episode_length=True), "True"),
    (dict(name="pendulum", action_history=-1), "-1"),
    (dict(name="pendulum", action_history=1.5), "1.5"),
    (dict(name="pendulum", obs_delay="gauss"), "'gauss'"),
    (dict(name="pendulum", action_delay=[0.5, -0.5, 1.0]), "-0.5"),
    (dict(name="pendulum", obs_delay=[]), "empty"),
    (dict(name="pendulum", obs_delay=[0.2, 0.2]), "0.4"),
    (dict(name="pendulum", obs_delay=[float("nan"), 1.0]), "nan"),
    (dict(name="pendulum", sim_reset="sometimes"), "'sometimes'"),
])
def test_invalid_inputs_raise(kwargs, needle):
    with pytest.raises(ValueError) as e:
        envs.make(**kwargs)
    assert needle in str(e.value)
    if kwargs["name"] == "pendulumm":
        for n in envs.names():
            assert n in str(e.value)


def test_wrapper_validates_directly():
    sim = EpisodeWrapper(Pendulum(), 10, 1)
    with pytest.raises(ValueError, match="-2"):
        DelayWrapper(sim, action_history=-2)
    with pytest.raises(ValueError, match="'x'"):
        DelayWrapper(sim, sim_reset="x")
