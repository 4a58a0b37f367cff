"""The baselines (State Augmentation-MLP, BPQL): inputs, critic views, learning."""

from __future__ import annotations

import collections
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dadac_envs as envs
from dadac_jax.agent import baselines
from dadac_jax.core import delays
from dadac_jax.agent.learner import make_learner
from dadac_jax.agent.learner_config import LearnerConfig
from dadac_jax.training.trainer import TrainConfig, build, make_evaluate, train, transition_from_step
from dadac_jax.core.types import Batch

SMALL = dict(hidden_sizes=(32, 32), batch_size=16)


def _rollout(env, actions, key=0):
    """States before each step and after it (jitted scan), as numpy trees."""
    def body(s, a):
        nxt = env.step(s, a)
        return nxt, (s, nxt)

    s0 = env.reset(jax.random.PRNGKey(key))
    _, (before, after) = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(s0, actions)
    return before, after


def _hand_actions(n):
    # distinct, recognisable values: a_t = (t + 1) / 100 with alternating sign
    return jnp.asarray([[(-1) ** t * (t + 1) / 100.0] for t in range(n)], jnp.float32)


# ------------------------------------------------------------ history length
def test_history_lengths_and_replay_fields():
    gamma = delays.get("gamma")
    sa = make_learner(LearnerConfig(algo="state_aug_mlp", **SMALL), 3, 2, gamma)
    assert sa.action_history == gamma.max_delay and sa.window == 1
    assert sa.policy_input_size == 3 + gamma.max_delay * 2
    assert {"action_history", "true_obs", "next_true_obs", "env_reward"} <= set(sa.replay_fields)
    assert "next_action_history" not in sa.replay_fields  # derived, not stored
    d = int(np.floor(float(gamma.mean) + 0.5))
    bp = make_learner(LearnerConfig(algo="bpql", **SMALL), 3, 2, gamma)
    assert bp.action_history == d and bp.window == d + 1 and bp.policy_input_size == 3 + 2 * d
    assert bp.replay_fields == ("action_history",)
    bp4 = make_learner(LearnerConfig(algo="bpql", bpql_delay=4, **SMALL), 3, 2, gamma)
    assert bp4.action_history == 4 and bp4.window == 5
    bp0 = make_learner(LearnerConfig(algo="bpql", bpql_delay=0, **SMALL), 3, 2, gamma)
    assert bp0.action_history == 0 and bp0.window == 1 and bp0.replay_fields == ()
    for algo in ("dadac", "sac"):
        assert make_learner(LearnerConfig(algo=algo, **SMALL), 3, 2, gamma).action_history == 0
    with pytest.raises(ValueError, match="bpql_delay"):
        LearnerConfig(algo="bpql", bpql_delay=-1)


# ------------------------------------------------------ augmented observation
@pytest.mark.parametrize("algo, delay", [("state_aug_mlp", "uniform:0:3"), ("bpql", "fixed:2")])
def test_augmented_obs_is_delayed_obs_then_last_actions_sent(algo, delay):
    learner = make_learner(LearnerConfig(algo=algo, **SMALL), 1, 1, delay)
    h = learner.action_history
    env = envs.make("point", obs_delay=delay, episode_length=6, action_history=h)
    actions = _hand_actions(30)
    before, after = _rollout(env, actions)
    sent = collections.deque([0.0] * h, maxlen=h)
    resets = 0
    for t in range(30):
        obs_t = np.asarray(before.obs[t])
        info_t = jax.tree.map(lambda x: x[t], before.info)
        x_t = np.asarray(learner.policy_input(jnp.asarray(obs_t), info_t))
        np.testing.assert_array_equal(x_t, np.concatenate([obs_t, np.asarray(sent, np.float32)]),
                                      err_msg=f"step {t}")
        sent.append(float(actions[t, 0]))
        if float(after.done[t]) > 0:  # the next episode starts with no actions sent
            sent = collections.deque([0.0] * h, maxlen=h)
            resets += 1
    assert resets >= 3


# --------------------------------------------------------------- critic views
def _window_batches(learner, env, actions, window):
    """Every window of a rollout, stacked by hand from replay transitions."""
    before, after = _rollout(env, actions)
    tr = transition_from_step(learner, before, actions, after)
    n = actions.shape[0] - window + 1
    take = lambda x: jnp.stack([x[i:i + window] for i in range(n)])  # noqa: E731
    batch = Batch(obs=take(tr.obs), action=take(tr.action), reward=take(tr.reward),
                  next_obs=take(tr.next_obs), terminated=take(tr.terminated),
                  truncated=take(tr.truncated), mask=jnp.ones((n, window), bool),
                  extras={k: take(v) for k, v in tr.extras.items()})
    return batch, before, after


def test_state_aug_oracle_critic_sees_true_obs_and_env_reward():
    delay = "uniform:0:3"
    learner = make_learner(LearnerConfig(algo="state_aug_mlp", **SMALL), 1, 1, delay)
    env = envs.make("point", obs_delay=delay, episode_length=8, action_history=learner.action_history)
    actions = _hand_actions(60)
    batch, before, after = _window_batches(learner, env, actions, learner.window)
    v = baselines.state_aug_view(batch)
    c = v.critic
    np.testing.assert_array_equal(c.obs[:, 0], before.info["true_obs"])          # s_t
    np.testing.assert_array_equal(c.next_obs[:, 0], after.info["next_true_obs"])  # s_{t+1}
    np.testing.assert_array_equal(c.reward[:, 0], after.info["env_reward"])      # rho_t
    np.testing.assert_array_equal(c.action[:, 0], actions)
    np.testing.assert_array_equal(c.terminated[:, 0], after.info["env_terminated"] > 0)
    # frozen steps (the simulator's episode over, the final packet in flight) are masked
    stepped = np.asarray(after.info["env_stepped"]) > 0
    np.testing.assert_array_equal(c.mask[:, 0], stepped)
    assert (~stepped).sum() > 0 and stepped.sum() > 0
    # the true obs differs from the delayed obs the actor sees
    assert not np.array_equal(np.asarray(c.obs[:, 0]), np.asarray(batch.obs[:, 0]))
    # next actor input = the augmented obs the actor meets at t + 1 (no reset between)
    cont = np.asarray(after.done) == 0
    want = jax.vmap(learner.policy_input)(after.obs, after.info)
    np.testing.assert_array_equal(np.asarray(v.next_actor_input[:, 0])[cont], np.asarray(want)[cont])
    np.testing.assert_array_equal(
        v.actor_input, jax.vmap(learner.policy_input)(before.obs, before.info))


def test_bpql_beta_critic_sees_the_state_the_action_met_under_its_delay():
    """Under the constant delay BPQL assumes, its beta transition is the undelayed one."""
    d = 2
    learner = make_learner(LearnerConfig(algo="bpql", **SMALL), 1, 1, f"fixed:{d}")
    assert learner.action_history == d and learner.window == d + 1
    env = envs.make("point", obs_delay=f"fixed:{d}", episode_length=10, action_history=d)
    actions = _hand_actions(60)
    batch, before, after = _window_batches(learner, env, actions, learner.window)
    v = baselines.bpql_view(batch, d)
    c = v.critic
    n = c.obs.shape[0]
    ok = np.asarray(c.mask[:, 0])
    assert ok.sum() > 20 and (~ok).sum() > 0  # windows crossing an episode end are invalid
    true_obs = np.asarray(before.info["true_obs"])[:n]
    np.testing.assert_array_equal(np.asarray(c.obs[:, 0])[ok], true_obs[ok])            # s_t
    np.testing.assert_array_equal(np.asarray(c.next_obs[:, 0])[ok],
                                  np.asarray(after.info["next_true_obs"])[:n][ok])      # s_{t+1}
    np.testing.assert_array_equal(np.asarray(c.reward[:, 0])[ok],
                                  np.asarray(after.info["env_reward"])[:n][ok])         # rho_t
    np.testing.assert_array_equal(c.action[:, 0], actions[:n])
    # the beta critic's state has no actions appended: the non-augmented obs
    assert c.obs.shape[-1] == env.observation_size
    assert v.actor_input.shape[-1] == env.observation_size + d * env.action_size


def _kernel_rows(params, layer):
    """Input rows of the kernel of ``layer`` (the critic's twin heads share a leading axis)."""
    return next(x.shape[-2] for p, x in jax.tree_util.tree_leaves_with_path(params)
                if f"['{layer}']['kernel']" in jax.tree_util.keystr(p))


@pytest.mark.parametrize("algo", ["state_aug_mlp", "bpql"])
def test_critic_on_the_non_augmented_state_actor_on_the_augmented(algo):
    obs, act = 3, 2
    learner = make_learner(LearnerConfig(algo=algo, bpql_delay=2, **SMALL), obs, act, "fixed:3")
    state = learner.init(jax.random.PRNGKey(0))
    h = learner.action_history
    assert h > 0
    critic = state.params.critic
    assert _kernel_rows(critic, "obs_in") + _kernel_rows(critic, "action_in") == obs + act
    assert _kernel_rows(state.params.actor, "hidden_0") == obs + h * act
    # The critic step reads the critic's state, not the delayed obs at t.
    w, b = learner.window, 16
    ks = jax.random.split(jax.random.PRNGKey(1), 8)
    extras = {"action_history": jax.random.normal(ks[0], (b, w, h, act))}
    if algo == "state_aug_mlp":
        extras.update(true_obs=jax.random.normal(ks[1], (b, w, obs)),
                      next_true_obs=jax.random.normal(ks[2], (b, w, obs)),
                      env_reward=jax.random.normal(ks[3], (b, w)),
                      env_terminated=jnp.zeros((b, w)), env_truncated=jnp.zeros((b, w)),
                      env_stepped=jnp.ones((b, w)))
    batch = Batch(obs=jax.random.normal(ks[4], (b, w, obs)),
                  action=jax.random.uniform(ks[5], (b, w, act), minval=-1, maxval=1),
                  reward=jax.random.normal(ks[6], (b, w)),
                  next_obs=jax.random.normal(ks[7], (b, w, obs)),
                  terminated=jnp.zeros((b, w), bool), truncated=jnp.zeros((b, w), bool),
                  mask=jnp.ones((b, w), bool), extras=extras)
    step = jax.jit(learner.critic_step)
    loss = lambda bt: float(step(state, bt, jax.random.PRNGKey(2))[1]["critic_loss"])  # noqa: E731
    base = loss(batch)
    shifted_obs0 = batch._replace(obs=batch.obs.at[:, 0].add(5.0))
    assert loss(shifted_obs0) == base  # the delayed obs at t is the actor's, not the critic's
    if algo == "state_aug_mlp":
        moved = batch._replace(extras=dict(extras, true_obs=extras["true_obs"] + 5.0))
    else:
        moved = batch._replace(obs=batch.obs.at[:, h].add(5.0))
    assert loss(moved) != base


def test_trainer_makes_the_env_with_the_history_and_refuses_a_wrong_one():
    cfg = TrainConfig(env="point", obs_delay="uniform:0:3", total_steps=100, replay_size=100,
                      learner=LearnerConfig(algo="state_aug_mlp", **SMALL))
    assert cfg.make_env().action_history == 3
    bp = dataclasses.replace(cfg, learner=LearnerConfig(algo="bpql", **SMALL))
    assert bp.make_env().action_history == 2  # round(mean of U{0..3}) = round(1.5) = 2
    with pytest.raises(ValueError, match="action_history=3"):
        build(cfg, envs.make("point", obs_delay="uniform:0:3"))


# ------------------------------------------------------------------ learning
@pytest.mark.slow
@pytest.mark.parametrize("algo", ["state_aug_mlp", "bpql"])
def test_baseline_learns_the_delayed_point_task(algo):
    """Through the real trainer; the bound is out of reach of a random or untrained policy."""
    learner = LearnerConfig(algo=algo, hidden_sizes=(64, 64), batch_size=128, gamma=0.9,
                            critic_lr=1e-3, actor_lr=1e-3, alpha_lr=1e-3, tau=0.01)
    cfg = TrainConfig(env="point", obs_delay="uniform:0:2", num_envs=16, total_steps=8000,
                      warmup_steps=960, utd=0.25, replay_size=8000, chunk_steps=2000,
                      eval_every=8000, eval_episodes=64, learner=learner)
    make_policy, params, rows = train("point", cfg, progress=False)
    learned = [r["return_mean"] for r in rows if r["kind"] == "eval"][-1]
    c = build(cfg)
    # The returned policy acts on an env state's obs and info, like the trainer.
    policy = make_policy(jax.tree.map(lambda x: x[0], params))
    s = jax.vmap(c.env.reset)(jax.random.split(jax.random.PRNGKey(5), 4))
    want = c.learner.act(jax.tree.map(lambda x: x[0], params),
                         jax.vmap(c.learner.policy_input)(s.obs, s.info), jax.random.PRNGKey(0),
                         deterministic=True)
    np.testing.assert_array_equal(policy(s.obs, info=s.info), want)
    with pytest.raises(ValueError, match="info=state.info"):
        policy(s.obs)
    evaluate = jax.jit(make_evaluate(cfg, c.env, c.learner))
    untrained = jax.vmap(c.learner.init)(jax.random.split(jax.random.PRNGKey(0), 1))
    frozen = float(evaluate(untrained, jax.random.PRNGKey(1)).mean())

    env = c.env

    def random_episode(key):
        s = env.reset(key)

        def body(carry, k):
            s, ret, alive = carry
            s = env.step(s, jax.random.uniform(k, (1,), minval=-1.0, maxval=1.0))
            return (s, ret + jnp.where(alive, s.reward, 0.0), alive & (s.done <= 0)), None

        (_, ret, _), _ = jax.lax.scan(body, (s, 0.0, True), jax.random.split(key, 30))
        return ret

    random_ret = float(jnp.mean(jax.jit(jax.vmap(random_episode))(
        jax.random.split(jax.random.PRNGKey(2), 128))))
    print(f"{algo}: learned {learned:.2f} frozen {frozen:.2f} random {random_ret:.2f}")
    bound = -6.0
    assert frozen < bound and random_ret < bound
    assert learned > bound, (learned, frozen, random_ret)
