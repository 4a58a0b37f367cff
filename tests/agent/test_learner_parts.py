"""Each named part of the learner's update (:mod:`dadac_jax.agent.updates`,
the exact estimator of :mod:`dadac_jax.agent.estimators`) against the numpy
references of ``test_learner_by_hand`` (the same fixture batch, PMF and
hyperparameters), and the algorithm table."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from dadac_jax.agent import algorithms, baselines, estimators as E, learner as L, updates as U
from dadac_jax.agent.learner_config import LearnerConfig
from tests.agent.test_learner_by_hand import (ACT, B, CLIP_SCALE, DSAC_EPS, GAMMA, KEY, OBS, PMF, TAU_B,
                                  compiled, f64, initial_state, make_batch, ref_discounts,
                                  ref_dsac_t, ref_offset_weights, ref_tanh_gaussian, ref_twin_mse)

RTOL, ATOL = 1e-5, 1e-6


def view_of(batch):
    """The plain critic view (dadac's): the window, the obs as actor input."""
    return L.critic_view(algorithms.get("dadac"), batch, 0, L.default_policy_input)


def test_make_target_offsets_support():
    offsets = E.make_target_offsets(PMF, "one")
    assert offsets.window == 4 and offsets.support == slice(1, 4) and not offsets.full_support
    gappy = E.make_target_offsets((0.5, 0.0, 0.5), "offset")
    np.testing.assert_array_equal(gappy.support, [0, 2])
    assert E.make_target_offsets((1.0,), "one").full_support
    with pytest.raises(ValueError, match="discount_mode"):
        E.make_target_offsets(PMF, "geometric")


def test_exact_prepare_weights_zeroing_and_support():
    batch = make_batch()
    exact = E.exact(E.make_target_offsets(PMF, "one"))
    prep = jax.jit(lambda b, k: exact.prepare(view_of(b), k, ACT))(batch, KEY)
    flags = [np.asarray(x) for x in (batch.terminated, batch.truncated, batch.mask)]
    w, valid = ref_offset_weights(np.array(PMF), *flags)
    np.testing.assert_allclose(prep.weights, w, rtol=RTOL, atol=ATOL)
    np.testing.assert_array_equal(prep.valid, valid)
    used = w > 0
    np.testing.assert_array_equal(prep.reward, np.where(used, np.asarray(batch.reward), 0.0))
    assert prep.next_obs.shape == (B, 3, OBS) and prep.noise.shape == (B, 3, ACT)  # offsets 1..3
    np.testing.assert_array_equal(
        prep.next_obs, np.where(used[..., None], np.asarray(batch.next_obs), 0.0)[:, 1:])
    assert np.isfinite(np.asarray(prep.next_obs)).all()  # sample 4's NaN at t+3 is zeroed
    np.testing.assert_array_equal(prep.noise, np.asarray(jax.random.normal(KEY, (B, 4, ACT)))[:, 1:])
    back = E.on_window(exact.offsets, prep.noise)
    assert back.shape == (B, 4, ACT) and not np.asarray(back[:, 0]).any()


def test_target_values_against_numpy():
    c = compiled("dadac", "one")
    state = initial_state(c, "fresh")
    rng = np.random.default_rng(0)
    next_obs = rng.normal(size=(B, 3, OBS)).astype(np.float32)
    noise = rng.normal(size=(B, 3, ACT)).astype(np.float32)
    values = jax.jit(lambda s: U.target_values(
        c.learner.actor, c.learner.critic, s.params.actor, s.target_critic, s.params.log_alpha,
        next_obs, next_obs, noise))(state)
    mean, log_std = (f64(x) for x in c.actor(state.params.actor, next_obs))
    a_next, log_pi = ref_tanh_gaussian(mean, log_std, f64(noise))
    out = c.critic(state.target_critic, next_obs, a_next.astype(np.float32))
    np.testing.assert_allclose(values.mean, np.moveaxis(f64(out.mean), 0, -1), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(values.std, np.moveaxis(f64(out.std), 0, -1), rtol=1e-4, atol=1e-5)
    alpha = math.exp(float(state.params.log_alpha))
    np.testing.assert_allclose(values.entropy_term, alpha * log_pi, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("mode", ["one", "offset"])
@pytest.mark.parametrize("distributional", [True, False])
def test_critic_targets_against_numpy(mode, distributional):
    batch = make_batch()
    exact = E.exact(E.make_target_offsets(PMF, mode))
    prep = exact.prepare(view_of(batch), KEY, ACT)
    rng = np.random.default_rng(3)
    mean = rng.normal(size=(B, 3, 2)).astype(np.float32)
    std = np.abs(rng.normal(size=(B, 3, 2))).astype(np.float32) + 0.1
    ent = rng.normal(size=(B, 3)).astype(np.float32)
    values = U.TargetValues(jnp.asarray(mean), jnp.asarray(std) if distributional else None,
                            jnp.asarray(ent))
    k_z = jax.random.PRNGKey(11)
    tgt = U.critic_targets(exact, prep, batch.terminated, values, jnp.float32(GAMMA), k_z,
                           distributional)

    w = f64(prep.weights)
    used = w > 0
    r = np.where(used, f64(batch.reward), 0.0)
    boot = ref_discounts(GAMMA, 4, mode)[None] * (1.0 - np.asarray(batch.terminated))
    pad = lambda x: np.concatenate([np.zeros_like(x[:, :1]), x], axis=1)  # noqa: E731  support 1..3
    m, s, e = pad(f64(mean)), pad(f64(std)), pad(f64(ent))
    y = r + boot * (m.min(axis=-1) - e)
    np.testing.assert_allclose(np.where(used, tgt.y, 0.0), np.where(used, y, 0.0), rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(tgt.y_bar, np.sum(np.where(used, w * y, 0.0), axis=-1), rtol=RTOL,
                               atol=ATOL)
    if not distributional:
        assert tgt.z is None
        return
    first = m[..., 0] <= m[..., 1]
    xi = np.clip(f64(jax.random.normal(k_z, (B, 4))), -3, 3)
    z = r + boot * (np.where(first, m[..., 0], m[..., 1]) + np.where(first, s[..., 0], s[..., 1])
                    * xi - e)
    np.testing.assert_allclose(np.where(used, tgt.z, 0.0), np.where(used, z, 0.0), rtol=RTOL,
                               atol=ATOL)


@pytest.mark.parametrize("which", ["fresh", "carried"])
@pytest.mark.parametrize("algo", ["dadac", "sac_vc"])
def test_critic_loss_value_and_gradient_against_numpy(algo, which):
    c = compiled(algo, "one")
    state = initial_state(c, which)
    distributional = algo == "dadac"
    rng = np.random.default_rng(5)
    valid = np.array([True, True, True, False, True, True, True, True])
    w = rng.dirichlet(np.ones(4), size=B).astype(np.float32)
    y = rng.normal(size=(B, 4)).astype(np.float32)
    z = (y + rng.normal(size=(B, 4))).astype(np.float32)
    tgt = U.CriticTargets(jnp.asarray(y), jnp.asarray(np.sum(w * y, -1)),
                          jnp.asarray(z) if distributional else None)
    obs = rng.normal(size=(B, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(B, ACT)).astype(np.float32)

    def loss(params):
        return U.critic_loss(c.learner.critic, params, obs, act, tgt, w, valid, state.b,
                             state.omega, state.step == 0, jnp.float32(TAU_B), distributional,
                             DSAC_EPS, CLIP_SCALE)

    (value, stats), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(state.params.critic)
    out = c.critic(state.params.critic, obs, act)
    mu = f64(out.mean)
    n = valid.sum()
    if distributional:
        sigma = f64(out.std)
        batch_sigma = np.sum(np.where(valid, sigma, 0), -1) / n
        batch_var = np.sum(np.where(valid, sigma ** 2, 0), -1) / n
        if which == "fresh":
            b, omega = batch_sigma, batch_var
        else:
            b = (1 - TAU_B) * f64(state.b) + TAU_B * batch_sigma
            omega = (1 - TAU_B) * f64(state.omega) + TAU_B * batch_var
        want, d_mu, d_sigma, _ = ref_dsac_t(mu, sigma, f64(y), f64(z), f64(w), b, omega, valid)
        np.testing.assert_allclose(stats.b, b, rtol=RTOL, atol=ATOL)
        np.testing.assert_allclose(stats.omega, omega, rtol=RTOL, atol=ATOL)
        np.testing.assert_allclose(stats.mean_sigma, batch_sigma.mean(), rtol=RTOL)
    else:
        want, d_mu = ref_twin_mse(mu, f64(y), f64(w), valid)
        d_sigma = None
        np.testing.assert_array_equal(stats.b, state.b)
    np.testing.assert_allclose(float(value), want, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(stats.mean_q, np.sum(np.where(valid, mu.mean(0), 0)) / n, rtol=RTOL)
    f32 = lambda x: None if x is None else jnp.asarray(x, jnp.float32)  # noqa: E731
    expected = c.critic_grads(state.params.critic, obs, act, f32(d_mu), f32(d_sigma))
    for g, e in zip(jax.tree.leaves(grads), jax.tree.leaves(expected)):
        np.testing.assert_allclose(g, e, rtol=1e-4, atol=1e-6)


def test_policy_loss_against_numpy():
    c = compiled("dadac", "one")
    state = initial_state(c, "fresh")
    rng = np.random.default_rng(9)
    x = rng.normal(size=(B, OBS)).astype(np.float32)
    mask = np.array([True] * 6 + [False] * 2)
    alpha = jnp.float32(0.7)
    key = jax.random.PRNGKey(4)
    loss, log_prob = jax.jit(lambda s: U.policy_loss(
        c.learner.actor, c.learner.critic, s.params.actor, s.params.critic, x, x, mask, alpha,
        key))(state)
    mean, log_std = (f64(v) for v in c.actor(state.params.actor, x))
    a, log_pi = ref_tanh_gaussian(mean, log_std, f64(jax.random.normal(key, (B, ACT))))
    q = f64(c.critic(state.params.critic, x, a.astype(np.float32)).mean)
    per_sample = 0.7 * log_pi - q.min(axis=0)
    np.testing.assert_allclose(float(loss), per_sample[mask].mean(), rtol=1e-4)
    np.testing.assert_allclose(log_prob, log_pi, rtol=1e-4, atol=1e-5)


def test_the_algorithm_table_is_what_the_learner_uses():
    assert algorithms.ALGOS == tuple(algorithms.ALGORITHMS)
    delay_max, delay_mean = 6, 2.097
    for name, row in algorithms.ALGORITHMS.items():
        config = LearnerConfig(algo=name)
        assert config.algorithm is row
        assert (config.distributional, config.value_correction) == (row.distributional,
                                                                    row.value_correction)
        assert algorithms.ALGO_DESCRIPTIONS[name] == row.description
    rows = algorithms.ALGORITHMS
    assert rows["state_aug_mlp"].history(delay_max, delay_mean, None) == 6
    assert rows["bpql"].history(delay_max, delay_mean, None) == 2
    assert rows["bpql"].history(delay_max, delay_mean, 4) == 4
    assert rows["bpql"].window(1, 2) == 3 and rows["dadac"].window(7, 0) == 7
    assert rows["dadac"].replay_fields(0) == () and rows["bpql"].replay_fields(2) == (
        "action_history",)
    assert rows["state_aug_mlp"].replay_fields(6) == ("action_history", "true_obs",
                                                      "next_true_obs", "env_reward",
                                                      "env_terminated", "env_truncated",
                                                      "env_stepped")
    assert rows["state_aug_mlp"].view is baselines.state_aug_view
    with pytest.raises(ValueError, match="algo must be one of .*'ppo'"):
        LearnerConfig(algo="ppo")


def _constants(c):
    cfg = c.learner.config
    exact = E.exact(E.make_target_offsets(c.learner.pmf, cfg.discount_mode))
    return U.UpdateConstants(c.learner.actor, c.learner.critic,
                             optax.scale_by_adam(eps=cfg.adam_eps), exact, cfg.distributional,
                             cfg.dsac_eps, cfg.clip_scale, cfg.target_policy,
                             cfg.target_policy_tau)


@pytest.mark.parametrize("algo", ["dadac", "sac"])
def test_critic_update_against_the_by_hand_reference(algo):
    from tests.agent.test_learner_by_hand import reference_update

    c = compiled(algo, "one")
    state = initial_state(c, "fresh")
    batch = make_batch()
    consts = _constants(c)
    k_critic, _ = jax.random.split(KEY)  # the keys update() derives for its critic half
    k_next, k_z = jax.random.split(k_critic)

    @jax.jit
    def run(state, batch):
        window = consts.estimator.offsets.window
        b = jax.tree.map(lambda x: x[:, :window], batch)
        view = view_of(b)
        prep = consts.estimator.prepare(view, k_next, ACT)
        values = U.target_values(consts.actor, consts.critic, state.params.actor,
                                 state.target_critic, state.params.log_alpha, prep.next_input,
                                 prep.next_obs, prep.noise)
        return U.critic_update(consts, state, b, prep, values, k_z)

    new_state, metrics = run(state, batch)
    want = reference_update(c, state, batch, KEY, algo, "one")
    for name, value in want["metrics"].items():
        np.testing.assert_allclose(float(metrics[name]), value, rtol=RTOL, atol=ATOL, err_msg=name)
    np.testing.assert_allclose(new_state.b, want["b"], rtol=RTOL, atol=ATOL)
    assert int(new_state.step) == 1
    for after, expected in zip(jax.tree.leaves(new_state.params.critic),
                               jax.tree.leaves(want["critic"])):
        np.testing.assert_allclose(after, expected, rtol=1e-4, atol=1e-7)


def test_policy_update_polyak_and_temperature_direction():
    c = compiled("dadac", "one")
    state = initial_state(c, "fresh")
    consts = _constants(c)
    batch = make_batch()
    new = jax.jit(lambda s: U.policy_update(consts, s, view_of(batch), jax.random.PRNGKey(2)))(state)
    tau = float(state.hparams.tau)
    for old_t, online, new_t in zip(jax.tree.leaves(state.target_critic),
                                    jax.tree.leaves(state.params.critic),
                                    jax.tree.leaves(new.target_critic)):
        np.testing.assert_allclose(new_t, (1 - tau) * f64(old_t) + tau * f64(online), rtol=1e-5,
                                   atol=1e-7)
    for a, b in zip(jax.tree.leaves(new.params.critic), jax.tree.leaves(state.params.critic)):
        np.testing.assert_array_equal(a, b)  # the online critic is not the policy step's
    assert new.target_actor is None
    # The temperature moves to close the gap between the entropy and its target.
    entropy, target = float(new.last_policy.entropy), float(state.hparams.target_entropy)
    moved = float(new.params.log_alpha) - float(state.params.log_alpha)
    assert moved != 0 and np.sign(moved) == np.sign(target - entropy)
    # L_alpha = -log(alpha) * mean(log pi + target) = -log(alpha) * (target - entropy)
    np.testing.assert_allclose(float(new.last_policy.alpha_loss),
                               -float(state.params.log_alpha) * (target - entropy), rtol=1e-4)
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(new.params.actor),
                                                        jax.tree.leaves(state.params.actor)))
