"""The delayed env on pendulum: undelayed equivalence, shifts, which packet is
delivered under random delays, conservation, episode isolation, keys, vmap,
dtypes/compile-once, API and input errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers.training import AutoResetWrapper
from brax.envs.wrappers.training import EpisodeWrapper as BraxEpisodeWrapper

import dadac_envs as envs
from dadac_jax.core import delays
from dadac_envs.delay import PAYLOAD_FIELDS, DelayQueues, DelayWrapper, canonicalize
from dadac_envs.interface import EpisodeWrapper
from dadac_envs.pendulum import Pendulum

BASE_INFO = {"obs_age", "action_age", "true_obs", "env_reward", "env_terminated", "env_truncated",
             "env_stepped", "terminated", "truncated",
             "next_obs", "next_true_obs", "obs_arrivals", "action_arrivals"}
INT_INFO = {"obs_age", "action_age", "obs_arrivals", "action_arrivals"}


# Different XLA programs may round the same float maths differently in the
# last bit; bit-exact comparisons use one program or the integer test env.
CLOSE = dict(rtol=1e-5, atol=1e-5)
#: Two programs' trajectories over 100-200 steps: last-bit differences grow
#: (to 1e-4 with XLA's legacy CPU emitters, the tests' setting); a wrong action
#: or state is off by O(1).
DRIFT = dict(rtol=1e-3, atol=1e-3)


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
    for k in INT_INFO:
        assert s2.info[k].dtype == jnp.int32
    for k in BASE_INFO - INT_INFO:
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
    raw = AutoResetWrapper(BraxEpisodeWrapper(Pendulum(), 200, 1))  # Brax's own stack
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
    # Same simulator trajectory (the delay does not change physics here), by
    # two XLA programs whose last-bit differences the dynamics amplify.
    np.testing.assert_allclose(d.info["true_obs"], u.obs, **DRIFT)
    np.testing.assert_allclose(d.obs[k:], u.obs[:-k], **DRIFT)
    np.testing.assert_array_equal(d.obs[k:], d.info["true_obs"][:-k])  # same program: exact
    np.testing.assert_array_equal(d.obs[:k], np.broadcast_to(s0.obs, (k, 3)))
    np.testing.assert_allclose(d.reward[k:], u.reward[:-k], **DRIFT)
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


# --------------------------------------------- which packet is delivered
def _newest_arrived(held, packets, now):
    """The delivery rule in plain Python. ``packets`` maps a packet's send
    (creation) step to ``(delay, payload)``; it has arrived by step ``now``
    when send step + delay <= now. Returns the send step of the packet held
    after ``now``: the largest arrived send step, or ``held`` (the send step
    of the packet already held) when nothing newer arrived, so an older packet
    arriving late never replaces a newer one."""
    arrived = [c for c, (d, _) in packets.items() if c + d <= now]
    return max([held] + arrived)


def test_random_delays_deliver_newest_arrived_packet():
    """Under random delays, at each step ``t`` of an episode the agent holds
    the observation packet with the largest creation step ``c`` among those
    with ``c + delay_c <= t``, never one older than it already held, and the
    simulator applies the action chosen by the same rule on the action stream
    (zeros before the episode's first action arrives). The delay of every
    packet is the recorded draw; the expected packets, their ages, the held
    observation and the applied action (also seen in the point's physics,
    ``x' = clip(x + 0.25 a, -2, 2)``) are recomputed here step by step over
    several episodes of several vmapped envs."""
    n, T, L = 6, 300, 40
    env = envs.make("point", obs_delay="uniform:0:4", action_delay="uniform:0:3",
                    episode_length=L, record_delays=True)
    s0 = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(3), n))
    acts = jnp.asarray(np.random.default_rng(5).uniform(-1, 1, (T, n, 1)), jnp.float32)
    keys = ("obs_delay_sample", "action_delay_sample", "obs_age", "action_age", "true_obs",
            "next_obs", "next_true_obs")

    def body(s, a):
        s = jax.vmap(env.step)(s, a)
        return s, dict(obs=s.obs, done=s.done, applied=s.delay.applied,
                       **{k: s.info[k] for k in keys})

    _, out = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(s0, acts)
    out, acts = {k: np.asarray(v) for k, v in out.items()}, np.asarray(acts)
    n_together = n_late = n_episodes = 0
    for i in range(n):
        first = x = np.asarray(s0.obs[i])  # the episode's initial obs; the simulator's obs
        t, held, applied, obs_pk, act_pk = 0, -1, -1, {}, {}
        for g in range(T):  # g: step of the run, t: step within the episode
            where = f"env {i}, step {g} (episode step {t})"
            # Action stream: a_t is sent with its drawn delay; the newest arrived is applied.
            act_pk[t] = (int(out["action_delay_sample"][g, i]), acts[g, i])
            new = [c for c, (d, _) in act_pk.items() if c > applied and c + d <= t]
            applied = _newest_arrived(applied, act_pk, t)
            a = act_pk[applied][1] if applied >= 0 else np.zeros(1, np.float32)
            n_together += len(new) > 1
            n_late += any(c < applied and c + d == t for c, (d, _) in act_pk.items())
            # Physics applies it during the simulator's first L steps, then freezes.
            sim_x = out["next_true_obs"][g, i]
            expect_x = np.clip(x + 0.25 * a, -2, 2) if t < L else x
            np.testing.assert_allclose(sim_x, expect_x, rtol=0, atol=1e-6, err_msg=where)
            # Observation stream: the packet created now, then the newest arrived is held.
            obs_pk[t] = (int(out["obs_delay_sample"][g, i]), sim_x)
            new = [c for c, (d, _) in obs_pk.items() if c > held and c + d <= t]
            held = _newest_arrived(held, obs_pk, t)
            n_together += len(new) > 1
            n_late += any(c < held and c + d == t for c, (d, _) in obs_pk.items())
            delivered = obs_pk[held][1] if held >= 0 else first
            np.testing.assert_array_equal(out["next_obs"][g, i], delivered, err_msg=where)
            # Packets created from the simulator's L-th step on carry its time limit:
            # holding one ends the episode (and auto-resets: new obs, ages 0, zero action).
            done = held >= L - 1
            assert out["done"][g, i] == done, where
            if done:
                first = x = out["true_obs"][g, i]
                np.testing.assert_array_equal(out["obs"][g, i], first, err_msg=where)
                assert (out["obs_age"][g, i], out["action_age"][g, i]) == (0, 0), where
                np.testing.assert_array_equal(out["applied"][g, i], 0.0, err_msg=where)
                t, held, applied, obs_pk, act_pk = 0, -1, -1, {}, {}
                n_episodes += 1
            else:
                np.testing.assert_array_equal(out["obs"][g, i], delivered, err_msg=where)
                assert out["obs_age"][g, i] == t - held, where
                assert out["action_age"][g, i] == t - applied, where
                np.testing.assert_array_equal(out["applied"][g, i], a, err_msg=where)
                x, t = sim_x, t + 1
    # The run exercised the rule: several new packets arriving in the same
    # step, older packets arriving after a newer one, several episodes.
    assert n_together > 100 and n_late > 100 and n_episodes >= 5 * n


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
    """In the step where an agent's episode ends, the auto-reset leaves exactly
    the state of a new episode, written out here: both queues empty (every
    slot's send step -1), step counter 0, the zero action applied (sent at
    step -1), the new initial observation held (created at step -1, no flags),
    an empty action history and a simulator at step 0. Packet payload rows are
    not cleared (unreachable once their slots are empty), so from there the
    env must behave exactly like one whose payload rows are zero too."""
    env = envs.make("pendulum", obs_delay="double_gaussian", action_delay="gamma",
                    episode_length=12, action_history=3)
    ka, ko = env.action_delay.max_delay + 1, env.obs_delay.max_delay + 1  # ring buffer slots

    def new_episode(key, obs):
        """The queues of a new episode (payload rows zero) holding ``obs``."""
        f32, i32, no, zero = np.float32, np.int32, np.bool_(False), np.float32(0)
        q = DelayQueues(
            key=key, t=i32(0),
            act_buf=np.zeros((ka, 1), f32), act_sent=np.full(ka, -1, i32),
            act_arrive=np.zeros(ka, i32), applied=np.zeros(1, f32), applied_sent=i32(-1),
            obs_buf=np.zeros((ko, 3), f32), obs_sent=np.full(ko, -1, i32),
            obs_arrive=np.zeros(ko, i32), obs_reward=np.zeros(ko, f32),
            obs_term=np.zeros(ko, bool), obs_trunc=np.zeros(ko, bool),
            held_obs=obs, held_sent=i32(-1), held_term=no, held_trunc=no,
            history=np.zeros((3, 1), f32),
            sim=dict(obs=obs, reward=zero, done=zero, metrics={},
                     info=dict(steps=zero, truncation=zero, episode_done=zero,
                               episode_metrics=dict(length=zero, sum_reward=zero))),
            sim_init=None)
        return jax.tree.map(jnp.asarray, q)

    s = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    meta = {f: None for f in PAYLOAD_FIELDS}  # compare everything but the payload rows
    strip = lambda x: x.replace(delay=x.delay.replace(**meta))
    seen = 0
    for t in range(120):
        prev_key = s.delay.key
        s = step(s, jnp.full((1,), 0.5))
        if float(s.done):
            seen += 1
            q = s.delay
            # The key is the only thing carried over (delay draws are not reused).
            clean = new_episode(q.key, s.info["true_obs"])
            jax.tree.map(np.testing.assert_array_equal, q.replace(**meta), clean.replace(**meta))
            assert int(q.t) == 0 and int(q.held_sent) == -1
            assert int(s.info["obs_age"]) == 0 and int(s.info["action_age"]) == 0
            np.testing.assert_array_equal(s.info["action_history"], 0.0)
            np.testing.assert_array_equal(s.obs, s.info["true_obs"])
            assert float(q.sim["info"]["steps"]) == 0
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
    # A vmapped env equals the same env run alone (another program).
    _, single = _scan(env, env.reset(keys[5]), acts[:, 5])
    np.testing.assert_allclose(np.asarray(obs)[:, 5], single.obs, **DRIFT)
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
