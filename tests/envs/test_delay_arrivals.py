"""What an agent can measure of the delays, and a delay that drifts.

``info['obs_arrivals']`` / ``info['action_arrivals']`` (per delay, the packets
that arrived this step) against a plain-Python packet model over several
auto-reset episodes of vmapped envs, and their conservation over a long run;
``obs_delay_switch``: draws from the first distribution before the switch
step and from the second after it, on a clock that runs across auto-resets,
as traced state (one compile, and the switch step can be changed in the
state); bad switch specs are refused by name. Only the cheap pure-JAX envs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dadac_envs as envs
from dadac_jax.core import delays, env_info
from dadac_envs.delay import DelayWrapper


def _run(env, n, T, seed=0, state=None, fn=None):
    """``T`` vmapped steps of ``n`` envs with random actions; per step the
    done flag and the info dict (numpy), plus the state before and after."""
    s0 = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(seed), n)) if state is None else state
    acts = jnp.asarray(np.random.default_rng(seed).uniform(-1, 1, (T, n, 1)), jnp.float32)
    if fn is None:
        fn = _rollout_fn(env)
    s1, out = fn(s0, acts)
    return s0, s1, jax.tree.map(np.asarray, out)


def _rollout_fn(env, counter=None):
    def body(s, a):
        s = jax.vmap(env.step)(s, a)
        clock = s.delay.clock if s.delay.clock is not None else jnp.zeros_like(s.done)
        return s, dict(done=s.done, clock=clock, **s.info)

    def rollout(s, acts):
        if counter is not None:
            counter.append(1)  # runs once per trace
        return jax.lax.scan(body, s, acts)

    return jax.jit(rollout)


class PacketModel:
    """The two packet streams of one env, in plain Python: every packet sent
    at episode step ``c`` with delay ``d`` arrives at ``c + d``; the agent
    holds the newest arrived observation; the episode of the point task (no
    termination, time limit ``L``) ends when the agent holds a packet created
    at step ``L - 1`` or later (they carry the time-limit flag). Packets in
    flight at the end are lost with the episode."""

    def __init__(self, L):
        self.L = L
        self.new_episode()
        self.dropped_but_counted = 0

    def new_episode(self):
        self.t, self.held, self.obs, self.act = 0, -1, [], []

    def step(self, d_a, d_o):
        """Returns (delays of the action arrivals, of the obs arrivals, done)."""
        t = self.t
        self.act.append((t, d_a))
        self.obs.append((t, d_o))
        act_in = [d for c, d in self.act if c + d == t]
        obs_in = [(c, d) for c, d in self.obs if c + d == t]
        self.act = [(c, d) for c, d in self.act if c + d > t]
        self.obs = [(c, d) for c, d in self.obs if c + d > t]
        newest = max([self.held] + [c for c, _ in obs_in])
        self.dropped_but_counted += sum(c < newest for c, _ in obs_in)
        self.held = newest
        done = self.held >= self.L - 1
        if done:
            self.new_episode()
        else:
            self.t += 1
        return act_in, [d for _, d in obs_in], done


def _hist(ds, size):
    return np.bincount(np.asarray(ds, np.int64), minlength=size) if len(ds) else np.zeros(size)


CASES = [
    ("uniform_fixed", "uniform:0:4", "fixed:2", None),
    ("gamma_uniform", "gamma", "uniform:0:3", None),
    ("gaps", [0.3, 0.0, 0.0, 0.7], [0.5, 0.0, 0.5], None),
    ("switch_grows_ring", "uniform:0:4", "gamma", (40, [0.5, 0, 0, 0, 0, 0, 0.5])),
]


@pytest.mark.parametrize("label, obs_delay, action_delay, switch", CASES, ids=[c[0] for c in CASES])
def test_arrivals_match_a_plain_python_packet_model(label, obs_delay, action_delay, switch):
    """Step by step, over several auto-reset episodes of 4 vmapped envs, each
    arrival vector is the histogram by delay of the packets the model says
    arrive that step (the dropped late ones included); the done flags agree,
    so the episodes line up; reset returns zero vectors of fixed length."""
    n, T, L = 4, 300, 12
    env = envs.make("point", obs_delay=obs_delay, action_delay=action_delay, episode_length=L,
                    record_delays=True, obs_delay_switch=switch)
    second = env.obs_delay_switch[1] if switch else env.obs_delay
    ko = max(env.obs_delay.max_delay, second.max_delay) + 1
    ka = env.action_delay.max_delay + 1
    assert (env.obs_arrivals_size, env.action_arrivals_size) == (ko, ka)
    s0, _, out = _run(env, n, T, seed=len(label))
    for k, size in (("obs_arrivals", ko), ("action_arrivals", ka)):
        assert s0.info[k].shape == (n, size) and s0.info[k].dtype == jnp.int32
        np.testing.assert_array_equal(s0.info[k], 0)
        assert out[k].shape == (T, n, size) and out[k].dtype == np.int32
    episodes = dropped = 0
    for i in range(n):
        model = PacketModel(L)
        for g in range(T):
            where = f"{label}: env {i}, step {g}"
            act_in, obs_in, done = model.step(int(out["action_delay_sample"][g, i]),
                                              int(out["obs_delay_sample"][g, i]))
            np.testing.assert_array_equal(out["obs_arrivals"][g, i], _hist(obs_in, ko), err_msg=where)
            np.testing.assert_array_equal(out["action_arrivals"][g, i], _hist(act_in, ka),
                                          err_msg=where)
            assert out["done"][g, i] == done, where
            episodes += done
        dropped += model.dropped_but_counted
    assert episodes >= 10 * n, episodes
    # Older packets arriving after a newer one was delivered: counted all the same.
    assert dropped > 20, dropped
    if switch:  # the run went past the switch and drew the new, longer delays
        assert (out["obs_delay_sample"][switch[0]:] == 6).any()
        assert out["obs_arrivals"][:, :, 6].sum() > 0


@pytest.mark.parametrize("obs_delay, action_delay", [("gamma", "double_gaussian"),
                                                     ([0.2, 0.0, 0.5, 0.0, 0.3], "fixed:3")])
def test_arrivals_are_conserved_over_a_long_episode(obs_delay, action_delay):
    """With no episode end, every packet created arrives exactly once: the
    counts add up to the packets created minus those still in flight, and per
    delay they equal the histogram of the recorded draws of the packets that
    arrived (so nothing is counted twice, late or at the wrong delay)."""
    n, T = 3, 500
    env = envs.make("point", obs_delay=obs_delay, action_delay=action_delay,
                    episode_length=10 ** 6, record_delays=True)
    _, _, out = _run(env, n, T, seed=3)
    assert out["done"].sum() == 0
    created = np.arange(T)
    for k, draws in (("obs_arrivals", "obs_delay_sample"), ("action_arrivals", "action_delay_sample")):
        size = out[k].shape[-1]
        for i in range(n):
            d = out[draws][:, i]
            arrived = created + d <= T - 1
            in_flight = np.count_nonzero(~arrived)
            assert out[k][:, i].sum() == T - in_flight, (k, i)
            np.testing.assert_array_equal(out[k][:, i].sum(axis=0),
                                          np.bincount(d[arrived], minlength=size), err_msg=k)
            # The packet created at c is counted at step c + d, in entry d.
            for c in np.nonzero(arrived)[0][:50]:
                assert out[k][c + d[c], i, d[c]] >= 1, (k, i, c)
        # Long delays were in the run (some packets still in flight at its end).
        assert out[k][:, :, 1:].sum() > 0


def _signature(tree):
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, [(x.shape, x.dtype, bool(getattr(x, "weak_type", False))) for x in leaves]


@pytest.mark.parametrize("switch", [None, (3, "fixed:5")])
def test_reset_and_step_pytrees_match_and_compile_once(switch):
    env = envs.make("pendulum", obs_delay="gamma", action_delay="uniform:0:3",
                    obs_delay_switch=switch)
    s = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    s1 = step(s, jnp.ones(1))
    assert _signature(s) == _signature(s1)
    for _ in range(6):  # past the switch
        s1 = step(s1, jnp.ones(1))
    assert step._cache_size() == 1
    assert s1.info["obs_arrivals"].shape == (env.obs_arrivals_size,)
    assert env.obs_arrivals_size == 7  # gamma's 6 (+ 1), also with the switch to 5
    assert s1.info["action_arrivals"].shape == (4,)
    if switch is None:
        assert s1.delay.clock is None and s1.delay.obs_switch_at is None
    else:
        assert int(s1.delay.clock) == 7 and int(s1.delay.obs_switch_at) == 3
        assert s1.delay.clock.dtype == jnp.int32 and s1.delay.obs_switch_at.dtype == jnp.int32


def test_arrival_fields_are_in_the_contract():
    for name in ("obs_arrivals", "action_arrivals"):
        f = env_info.BY_NAME[name]
        assert f.describes == "step" and not f.optional and f.next_of is None
        assert name in envs.STEP_INFO_KEYS


# -------------------------------------------------------------- the switch
@pytest.mark.parametrize("first", ["fixed:1", "gamma"])
def test_switch_follows_the_clock_across_auto_resets(first):
    """Observation delays drawn at clock < S follow the first distribution,
    from S on the second (fixed:3), although episodes end and auto-reset on
    both sides of S: the clock counts the env's steps since its reset."""
    S, n, T, L = 23, 3, 70, 6
    env = envs.make("point", obs_delay=first, obs_delay_switch=(S, "fixed:3"), episode_length=L,
                    record_delays=True)
    _, s1, out = _run(env, n, T, seed=1)
    d = out["obs_delay_sample"]
    np.testing.assert_array_equal(out["clock"], np.broadcast_to(np.arange(1, T + 1)[:, None], (T, n)))
    np.testing.assert_array_equal(s1.delay.obs_switch_at, S)
    np.testing.assert_array_equal(d[S:], 3)
    assert np.isin(d[:S], delays.get(first).support).all()
    if first == "fixed:1":
        np.testing.assert_array_equal(d[:S], 1)
        # Arrivals: delay 1 only before the switch, delay 3 only once the last
        # delay-1 packet (created at S - 1) is in.
        np.testing.assert_array_equal(out["obs_arrivals"][:S, :, 3], 0)
        assert out["obs_arrivals"][S + 1:, :, :3].sum() == 0
        assert out["obs_arrivals"][S + 3:, :, 3].sum() > 0
    else:
        assert (d[:S] != 3).any()
    dones = out["done"] > 0
    assert dones[:S].sum(axis=0).min() >= 2 and dones[S:].sum(axis=0).min() >= 3
    # Well after the switch the held observation is never older than 3 steps, and
    # 3 steps old from the third step of an episode on.
    ages = out["obs_age"][S + 8:][~dones[S + 8:]]
    assert ages.max() == 3 and (ages == 3).mean() > 0.6


def test_switch_compiles_once_and_its_step_is_traced_state():
    """Chunks of a jitted scan across the switch trace once; writing another
    switch step into the state (here a different one per vmapped env) moves
    the switch without compiling again."""
    traces = []
    env = envs.make("point", obs_delay="fixed:1", obs_delay_switch=(25, "fixed:4"),
                    episode_length=9, record_delays=True)
    fn = _rollout_fn(env, traces)
    n, chunk = 3, 10
    s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), n))
    samples = []
    for c in range(6):
        _, s, out = _run(env, n, chunk, seed=c, state=s, fn=fn)
        samples.append(out["obs_delay_sample"])
    samples = np.concatenate(samples)
    np.testing.assert_array_equal(samples[:25], 1)
    np.testing.assert_array_equal(samples[25:], 4)
    # A new switch step per env, in the state.
    s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(1), n))
    s = s.replace(delay=s.delay.replace(obs_switch_at=jnp.asarray([0, 7, 1000], jnp.int32)))
    _, _, out = _run(env, n, chunk, seed=9, state=s, fn=fn)
    d = out["obs_delay_sample"]
    np.testing.assert_array_equal(d[:, 0], 4)
    np.testing.assert_array_equal(d[:, 1], [1] * 7 + [4] * 3)
    np.testing.assert_array_equal(d[:, 2], 1)
    assert len(traces) == 1 and fn._cache_size() == 1


def test_switch_uses_the_same_uniform_and_changes_nothing_else():
    """A switch to the same distribution reproduces the run without a switch
    draw for draw (one uniform per packet, inverse CDF); a switch beyond the
    run to a longer delay only widens the ring (and the arrival vector, with
    zeros): the same draws, deliveries and episode ends."""
    kw = dict(obs_delay="gamma", action_delay="uniform:0:3", episode_length=11, record_delays=True)
    n, T = 3, 120
    _, _, base = _run(envs.make("point", **kw), n, T)
    _, _, same = _run(envs.make("point", obs_delay_switch=(5, "gamma"), **kw), n, T)
    _, _, late = _run(envs.make("point", obs_delay_switch=(10 ** 6, "fixed:9"), **kw), n, T)
    ints = ("done", "obs_age", "action_age", "obs_delay_sample", "action_delay_sample",
            "action_arrivals")
    for other in (same, late):
        for k in ints:
            np.testing.assert_array_equal(other[k], base[k], err_msg=k)
        for k in ("next_obs", "true_obs", "env_reward"):
            np.testing.assert_allclose(other[k], base[k], rtol=1e-6, atol=1e-6, err_msg=k)
    np.testing.assert_array_equal(same["obs_arrivals"], base["obs_arrivals"])
    k = base["obs_arrivals"].shape[-1]
    assert late["obs_arrivals"].shape[-1] == 10
    np.testing.assert_array_equal(late["obs_arrivals"][..., :k], base["obs_arrivals"])
    np.testing.assert_array_equal(late["obs_arrivals"][..., k:], 0)
    assert base["done"].sum() > 10


def test_switch_properties_and_repr():
    env = envs.make("point", obs_delay="gamma", action_delay="fixed:2",
                    obs_delay_switch=(100, "uniform:0:9"))
    step, dist = env.obs_delay_switch
    assert step == 100 and dist == delays.uniform(0, 9)
    assert env.obs_delay == delays.get("gamma")  # the distribution before the switch
    assert env.total_delay == delays.convolve(delays.get("gamma"), delays.fixed(2))
    assert env.obs_delay_at(0) == env.obs_delay_at(99) == delays.get("gamma")
    assert env.obs_delay_at(100) == env.obs_delay_at(10 ** 7) == delays.uniform(0, 9)
    assert env.total_delay_at(99) == env.total_delay
    assert env.total_delay_at(100) == delays.convolve(delays.uniform(0, 9), delays.fixed(2))
    assert env.max_total_delay == 11 and env.obs_arrivals_size == 10
    assert "obs_delay_switch=(100, uniform:0:9)" in repr(env)
    plain = envs.make("point", obs_delay="gamma", action_delay="fixed:2")
    assert plain.obs_delay_switch is None and plain.max_total_delay == 8
    assert plain.obs_delay_at(10 ** 6) == plain.obs_delay and "switch" not in repr(plain)
    with pytest.raises(ValueError, match="-1"):
        env.obs_delay_at(-1)
    # A shorter second distribution: the largest total is the first one's.
    short = envs.make("point", obs_delay="gamma", obs_delay_switch=(0, "fixed:1"))
    assert short.max_total_delay == 6 and short.obs_arrivals_size == 7


@pytest.mark.parametrize("switch, needle", [
    ("fixed:3", "'fixed:3'"),
    ((3,), "(3,)"),
    ((1, "fixed:1", 2), "(1, 'fixed:1', 2)"),
    (5, "5"),
    ((-1, "fixed:3"), "-1"),
    ((2.5, "fixed:3"), "2.5"),
    ((True, "fixed:3"), "True"),
    ((2 ** 31, "fixed:3"), str(2 ** 31)),
    ((5, "gauss"), "'gauss'"),
    ((5, [0.5, -0.5, 1.0]), "-0.5"),
    ((5, [0.2, 0.2]), "0.4"),
])
def test_bad_switch_is_refused_by_name(switch, needle, monkeypatch):
    # envs.make refuses it before building the simulator.
    monkeypatch.setattr(envs, "make_simulator", lambda *a, **k: pytest.fail("simulator built"))
    with pytest.raises(ValueError) as e:
        envs.make("humanoid", obs_delay_switch=switch)
    assert needle in str(e.value) and "obs_delay_switch" in str(e.value)
    monkeypatch.undo()
    with pytest.raises(ValueError) as e:
        DelayWrapper(envs.make_simulator("point")[0], obs_delay_switch=switch)
    assert needle in str(e.value)
