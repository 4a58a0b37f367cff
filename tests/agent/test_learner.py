"""Learner: config validation, jit / vmap over seeds, determinism, schedule, masking."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dadac_jax.core import delays
from dadac_jax.agent.algorithms import ALGOS
from dadac_jax.agent.learner import LearnerState, make_learner
from dadac_jax.agent.learner_config import LearnerConfig
from dadac_jax.core.types import Batch

OBS, ACT, B = 5, 2, 16
SMALL = dict(hidden_sizes=(32, 32), batch_size=B)
DELAY = delays.get("gamma")  # K = 6


def make(algo, delay=DELAY, **kw):
    return make_learner(LearnerConfig(algo=algo, **{**SMALL, **kw}), OBS, ACT, delay)


def random_batch(key, window, b=B, extras=None):
    ks = jax.random.split(key, 6)
    return Batch(
        obs=jax.random.normal(ks[0], (b, window, OBS)),
        action=jax.random.uniform(ks[1], (b, window, ACT), minval=-1, maxval=1),
        reward=jax.random.normal(ks[2], (b, window)),
        next_obs=jax.random.normal(ks[3], (b, window, OBS)),
        terminated=jax.random.uniform(ks[4], (b, window)) < 0.1,
        truncated=jax.random.uniform(ks[5], (b, window)) < 0.05,
        mask=jnp.ones((b, window), bool),
        extras=extras or {},
    )


def random_extras(learner, key, window, b=B):
    """Random values for the extras a learner's replay_fields name (the baselines')."""
    shapes = {"action_history": (learner.action_history, ACT), "true_obs": (OBS,),
              "next_true_obs": (OBS,), "env_reward": (), "env_terminated": (),
              "env_truncated": (), "env_stepped": ()}
    out = {}
    for i, name in enumerate(learner.replay_fields):
        if name.endswith("age"):  # DCAC's packet ages: observation 1..2, action 0..1
            low = 1 if name.endswith("obs_age") else 0
            out[name] = jax.random.randint(jax.random.fold_in(key, i), (b, window), low, low + 2)
            continue
        x = jax.random.normal(jax.random.fold_in(key, i), (b, window) + shapes[name])
        out[name] = (x > 1.5).astype(jnp.float32) if name in ("env_terminated", "env_truncated") \
            else (x > -1.5).astype(jnp.float32) if name == "env_stepped" else x
    return out


def leaves_equal(a, b):
    return all(bool(jnp.array_equal(x, y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


_UPDATES = {}


def jitted_update(learner):
    key = (learner.config, learner.window)
    if key not in _UPDATES:
        _UPDATES[key] = jax.jit(learner.update)
    return _UPDATES[key]


# ------------------------------------------------------------------- config

@pytest.mark.parametrize("kwargs, needle", [
    (dict(algo="td3"), "'td3'"),
    (dict(critic_lr=-1.0), "critic_lr.*-1.0"),
    (dict(gamma=1.5), "gamma.*1.5"),
    (dict(tau=0.0), "tau.*0.0"),
    (dict(discount_mode="two"), "'two'"),
    (dict(policy_delay=0), "policy_delay.*0"),
    (dict(hidden_sizes=(64, 0)), r"hidden_sizes.*\(64, 0\)"),
    (dict(activation="swish2"), "'swish2'"),
    (dict(batch_size=2.5), "batch_size.*2.5"),
    (dict(target_entropy=float("nan")), "target_entropy.*nan"),
    (dict(matmul_dtype="float16"), "matmul_dtype.*'float16'"),
])
def test_config_validation_names_the_bad_value(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        LearnerConfig(**kwargs)


def test_config_defaults_are_the_papers():
    c = LearnerConfig()
    assert (c.algo, c.hidden_sizes, c.activation) == ("dadac", (256, 256, 256), "gelu")
    assert (c.critic_lr, c.actor_lr, c.alpha_lr, c.init_alpha) == (1e-4, 1e-4, 3e-4, 0.2)
    assert (c.gamma, c.tau, c.batch_size, c.policy_delay) == (0.99, 0.005, 256, 2)
    # Not in the paper's table: the discount per offset is the authors' code's
    # (settled by measurement), the rest this project's first choices.
    assert c.discount_mode == "one"
    assert (c.log_std_min, c.log_std_max, c.target_policy) == (-20.0, 2.0, False)
    assert c.target_entropy is None
    assert float(c.hyperparams(17).target_entropy) == -17.0
    assert LearnerConfig(hidden_sizes=[8, 8]).hidden_sizes == (8, 8)


def test_make_learner_validation():
    with pytest.raises(ValueError, match="obs_size"):
        make_learner(LearnerConfig(), 0, 2, None)
    with pytest.raises(ValueError, match="must sum to 1"):
        make_learner(LearnerConfig(), 3, 2, [0.5, 0.2])


@pytest.mark.parametrize("algo, window", [("sac", 1), ("dsac", 1), ("sac_vc", 7), ("dadac", 7)])
def test_window_and_pmf(algo, window):
    learner = make(algo)
    assert learner.window == window and learner.pmf.shape == (window,)
    assert learner.replay_fields == () and learner.config.algo == algo
    assert learner.config.distributional == (algo in ("dsac", "dadac"))
    if window > 1:
        np.testing.assert_allclose(learner.pmf, DELAY.pmf)
    # no delay: every variant degenerates to the one-step target
    assert make(algo, delay=None).window == 1


# -------------------------------------------------------------------- update

@pytest.mark.parametrize("algo", ALGOS)
def test_update_under_jit_is_finite_and_deterministic(algo):
    learner = make(algo)
    update = jitted_update(learner)
    state = learner.init(jax.random.key(0))
    batch = random_batch(jax.random.key(1), learner.window,
                         extras=random_extras(learner, jax.random.key(4), learner.window))
    s1, m1 = update(state, batch, jax.random.key(2))
    s2, m2 = update(state, batch, jax.random.key(2))
    assert leaves_equal(s1, s2) and leaves_equal(m1, m2)  # fixed key: identical update
    s3, _ = update(state, batch, jax.random.key(3))
    assert not leaves_equal(s1.params.critic, s3.params.critic)
    assert isinstance(s1, LearnerState) and int(s1.step) == 1
    assert jax.tree.structure(s1) == jax.tree.structure(state)
    want = {"critic_loss", "actor_loss", "alpha_loss", "alpha", "mean_sigma", "mean_q",
            "mean_valid_offsets", "entropy"}
    assert want <= set(m1)
    for k, v in m1.items():
        assert v.shape == () and np.isfinite(float(v)), k
    if learner.config.distributional:
        assert float(m1["mean_sigma"]) > 0 and np.all(np.asarray(s1.b) > 0)
    else:
        assert float(m1["mean_sigma"]) == 0.0
    s = s1
    for i in range(3):
        s, m = update(s, batch, jax.random.key(10 + i))
    assert all(np.isfinite(float(v)) for v in m.values())
    assert jitted_update(learner)._cache_size() == 1  # no recompiles


def test_update_vmapped_over_seeds_matches_single_seed():
    learner = make("dadac")
    seeds = jax.random.split(jax.random.key(0), 3)
    states = jax.vmap(learner.init)(seeds)
    batches = jax.vmap(lambda k: random_batch(k, learner.window))(jax.random.split(jax.random.key(1), 3))
    keys = jax.random.split(jax.random.key(2), 3)
    vs, vm = jax.jit(jax.vmap(learner.update))(states, batches, keys)
    assert vm["critic_loss"].shape == (3,)
    one = lambda x: jax.tree.map(lambda a: a[1], x)  # noqa: E731
    s1, m1 = jitted_update(learner)(one(states), one(batches), keys[1])
    for a, b in zip(jax.tree.leaves(one(vs)), jax.tree.leaves(s1)):
        np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(vm["critic_loss"][1], m1["critic_loss"], rtol=1e-5)
    # An unbatched schedule flag keeps the policy cond a real branch under vmap.
    # (lowered only: compiling it would double this test's time)
    flagged = jax.jit(jax.vmap(learner.update, in_axes=(0, 0, 0, None)))
    assert "stablehlo.case" in flagged.lower(states, batches, keys, jnp.bool_(True)).as_text()
    assert "stablehlo.case" not in jax.jit(jax.vmap(learner.update)).lower(
        states, batches, keys).as_text()
    # seeds differ
    assert not np.allclose(vs.params.critic["params"]["heads"]["mlp"]["out"]["kernel"][0],
                           vs.params.critic["params"]["heads"]["mlp"]["out"]["kernel"][1])


def test_policy_delay_schedule():
    learner = make("dadac", policy_delay=2)
    update = jitted_update(learner)
    s0 = learner.init(jax.random.key(0))
    batch = random_batch(jax.random.key(1), learner.window)
    s1, m1 = update(s0, batch, jax.random.key(2))  # step 0: critic only
    s2, m2 = update(s1, batch, jax.random.key(3))  # step 1: critic, then actor/alpha/target
    s3, m3 = update(s2, batch, jax.random.key(4))  # step 2: critic only
    changed = lambda a, b: not leaves_equal(a, b)  # noqa: E731
    for a, b in ((s0, s1), (s2, s3)):
        assert changed(a.params.critic, b.params.critic)
        assert not changed(a.params.actor, b.params.actor)
        assert not changed(a.target_critic, b.target_critic)
        assert not changed(a.params.log_alpha, b.params.log_alpha)
    assert changed(s1.params.actor, s2.params.actor) and changed(s1.target_critic, s2.target_critic)
    assert changed(s1.params.log_alpha, s2.params.log_alpha)
    # policy metrics are carried over on critic-only steps
    assert float(m3["actor_loss"]) == float(m2["actor_loss"]) != float(m1["actor_loss"])


@pytest.mark.parametrize("algo", ["dadac", "sac"])
def test_update_cycle_equals_sequential_updates(algo):
    learner = make(algo)
    state = learner.init(jax.random.key(0))
    batches = jax.vmap(lambda k: random_batch(k, learner.window))(
        jax.random.split(jax.random.key(1), 2))
    key = jax.random.key(5)
    cs, cm = jax.jit(learner.update_cycle)(state, batches, key)
    s = state
    keys = jax.random.split(key, 2)
    update = jitted_update(learner)
    seq = []
    for i in range(2):
        s, m = update(s, jax.tree.map(lambda x: x[i], batches), keys[i])
        seq.append(m)
    assert int(cs.step) == int(s.step) == 2
    for a, b in zip(jax.tree.leaves(cs), jax.tree.leaves(s)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    for name in cm:
        np.testing.assert_allclose(cm[name], [float(m[name]) for m in seq], rtol=1e-4, atol=1e-6)


def test_hyperparameters_are_traced():
    learner = make("sac")
    update = jitted_update(learner)
    state = learner.init(jax.random.key(0))
    batch = random_batch(jax.random.key(1), 1)
    frozen = state._replace(hparams=state.hparams._replace(critic_lr=jnp.float32(0.0)))
    s_frozen, _ = update(frozen, batch, jax.random.key(2))
    s_moving, _ = update(state, batch, jax.random.key(2))
    assert leaves_equal(s_frozen.params.critic, state.params.critic)
    assert not leaves_equal(s_moving.params.critic, state.params.critic)
    update(state._replace(hparams=state.hparams._replace(gamma=jnp.float32(0.5))), batch,
           jax.random.key(2))
    assert update._cache_size() == 1
    # init accepts hyperparameters too (e.g. vmapped over a sweep)
    hp = learner.config.hyperparams(ACT)._replace(critic_lr=jnp.array([1e-3, 1e-4]))
    states = jax.vmap(learner.init, in_axes=(0, type(hp)(*([None] * 2 + [None] * 5))._replace(
        critic_lr=0)))(jax.random.split(jax.random.key(0), 2), hp)
    np.testing.assert_allclose(states.hparams.critic_lr, [1e-3, 1e-4])


def test_discount_mode_reaches_the_target():
    batch = random_batch(jax.random.key(1), 7)
    batch = batch._replace(terminated=jnp.zeros_like(batch.terminated),
                           truncated=jnp.zeros_like(batch.truncated))
    out = {}
    for mode in ("offset", "one"):
        learner = make("sac_vc", discount_mode=mode)
        _, m = jitted_update(learner)(learner.init(jax.random.key(0)), batch, jax.random.key(2))
        out[mode] = float(m["mean_target"])
    # offsets k >= 2 are discounted gamma^k < gamma under "offset"; Q ~ 0 at init,
    # so the two targets differ, but only through the bootstrap term (small)
    assert out["offset"] != out["one"]
    assert abs(out["offset"] - out["one"]) < 0.1


@pytest.mark.parametrize("algo", ["dadac", "sac"])
def test_unused_positions_never_reach_the_update(algo):
    """Masked / post-episode positions hold NaN: the result equals zeros there."""
    learner = make(algo)
    w = learner.window
    batch = random_batch(jax.random.key(1), w)
    mask = np.ones((B, w), bool)
    term = np.zeros((B, w), bool)
    mask[0, :] = False      # sample 0: nothing written (no valid offset)
    unused = ~mask
    if w > 1:
        mask[1, 3:] = False     # sample 1: runs past the write head
        term[2, 1] = True       # sample 2: episode ends at t+1; t+2.. is the next episode
        unused = ~mask
        unused[2, 2:] = True
    batch = batch._replace(mask=jnp.asarray(mask), terminated=jnp.asarray(term),
                           truncated=jnp.zeros((B, w), bool))

    def poison(b, value):
        u = jnp.asarray(unused)
        return b._replace(
            obs=jnp.where(u[..., None], value, b.obs), next_obs=jnp.where(u[..., None], value, b.next_obs),
            action=jnp.where(u[..., None], value, b.action), reward=jnp.where(u, value, b.reward))

    update = jitted_update(learner)
    state = learner.init(jax.random.key(0))
    s_nan, m_nan = update(state, poison(batch, jnp.nan), jax.random.key(2))
    s_big, m_big = update(state, poison(batch, 1e6), jax.random.key(2))
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(s_nan))
    assert leaves_equal(s_nan, s_big) and leaves_equal(m_nan, m_big)
    assert float(m_nan["valid_fraction"]) == (B - 1) / B


@pytest.mark.parametrize("pmf, near", [
    ([0.0, 0.5, 0.5], [1e-9, 0.5, 0.5 - 1e-9]),   # contiguous support 1..K (sliced)
    ([0.5, 0.0, 0.5], [0.5, 1e-9, 0.5 - 1e-9]),   # a hole in the support (gathered)
])
def test_zero_probability_offsets_are_skipped_exactly(pmf, near):
    """Target networks run on the PMF's support only; same result as keeping them.

    (No episode ends in the batch: with an end, a near-zero offset could be
    the only valid one and would then get all the weight.)"""
    batch = random_batch(jax.random.key(1), 3)
    batch = batch._replace(terminated=jnp.zeros_like(batch.terminated),
                           truncated=jnp.zeros_like(batch.truncated))
    out = []
    for p in (pmf, near):
        learner = make("dadac", delay=delays.from_pmf(p))
        state = learner.init(jax.random.key(0))
        s, m = jax.jit(learner.critic_step)(state, batch, jax.random.key(2))
        m.pop("mean_valid_offsets")  # counts offsets with p_k > 0: 2 vs 3
        out.append((s, m))
    for a, b in zip(jax.tree.leaves(out[0]), jax.tree.leaves(out[1])):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_longer_batch_window_is_trimmed_and_short_is_refused():
    sac = make("sac")  # a sac learner takes a DADAC replay's windows
    state = sac.init(jax.random.key(0))
    batch = random_batch(jax.random.key(1), 4)
    trimmed = jax.tree.map(lambda x: x[:, :1], batch)
    a, _ = jax.jit(sac.update)(state, batch, jax.random.key(2))
    b, _ = jitted_update(sac)(state, trimmed, jax.random.key(2))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    learner = make("dadac")
    with pytest.raises(ValueError, match="window 3 is shorter"):
        jax.eval_shape(learner.update, learner.init(jax.random.key(0)),
                       random_batch(jax.random.key(1), 3), jax.random.key(2))


def test_act_batched_unbatched_deterministic():
    learner = make("dadac")
    state = jax.jit(learner.init)(jax.random.key(0))
    params = learner.acting_params(state)
    obs = jax.random.normal(jax.random.key(1), (7, OBS))
    act = jax.jit(learner.act, static_argnums=3)
    a = act(params, obs, jax.random.key(2), False)
    assert a.shape == (7, ACT) and np.all(np.abs(np.asarray(a)) <= 1)
    assert act(params, obs[0], jax.random.key(2), False).shape == (ACT,)
    det = act(params, obs, jax.random.key(2), True)
    np.testing.assert_array_equal(det, act(params, obs, jax.random.key(3), True))
    assert not np.allclose(det, a)
    mean, _ = jax.jit(learner.actor.apply)(params.actor, obs)
    np.testing.assert_allclose(det, np.tanh(mean), rtol=1e-5, atol=1e-6)
    traced = jax.jit(learner.act)(params, obs, jax.random.key(2), jnp.bool_(True))
    np.testing.assert_allclose(traced, det, rtol=1e-5, atol=1e-6)
    # vmapped over seeds
    states = jax.jit(jax.vmap(learner.init))(jax.random.split(jax.random.key(0), 2))
    acts = jax.jit(jax.vmap(learner.act, in_axes=(0, None, None)))(states.params, obs, jax.random.key(2))
    assert acts.shape == (2, 7, ACT)


def test_baseline_hooks_policy_input_and_extras():
    """An augmented actor input built from stored extras (how baselines plug in)."""
    hist = 3 * ACT

    def policy_input(obs, info):
        return jnp.concatenate([obs, info["action_history"]], axis=-1)

    learner = make_learner(LearnerConfig(algo="sac", **SMALL), OBS, ACT, None,
                           policy_input=policy_input, policy_input_size=OBS + hist,
                           replay_fields=("action_history", "next_action_history"))
    assert learner.replay_fields == ("action_history", "next_action_history")
    ks = jax.random.split(jax.random.key(3), 2)
    extras = {"action_history": jax.random.normal(ks[0], (B, 1, hist)),
              "next_action_history": jax.random.normal(ks[1], (B, 1, hist))}
    state = jax.jit(learner.init)(jax.random.key(0))
    kernel = state.params.actor["params"]["mlp"]["hidden_0"]["kernel"]
    assert kernel.shape[0] == OBS + hist
    seen = []

    def spy(obs, info):
        seen.append(sorted(info))
        return policy_input(obs, info)

    spied = learner._replace(update=make_learner(
        LearnerConfig(algo="sac", **SMALL), OBS, ACT, None, policy_input=spy,
        policy_input_size=OBS + hist).update)
    s, m = jax.eval_shape(spied.update, state, random_batch(jax.random.key(1), 1, extras=extras),
                          jax.random.key(2))
    assert m["critic_loss"].shape == ()
    assert seen and all(keys == ["action_history"] for keys in seen)
    inp = learner.policy_input(jnp.zeros((4, OBS)), {"action_history": jnp.zeros((4, hist))})
    assert jax.eval_shape(learner.act, state.params, inp, jax.random.key(0)).shape == (4, ACT)
