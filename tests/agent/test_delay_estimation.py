"""The online delay estimator (dadac_jax.agent.delay_estimation) and the learner
and trainer with an estimated delay (delay_model="estimated")."""

import dataclasses
import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dadac_envs as envs
from dadac_jax.agent import delay_estimation as est
from dadac_jax.core import delays
from dadac_jax.config import serialization
from dadac_jax.training import trainer as train
from dadac_jax.agent import learner as learner_lib
from dadac_jax.config import LearnerConfig
from dadac_jax.core.errors import ConfigError
from tests.agent.test_learner_by_hand import ACT, DELAY, OBS, PMF, make_batch
from tests.support.runs import (TINY_FLAGS, assert_trees_equal, cli_refusal, finish, load_state,
                                main, start_cli, train_rows)

pytestmark = pytest.mark.xdist_group("test_delay_estimation")  # one xdist worker computes its module fixtures

N_ENVS = 8


def measure(env, steps, max_delay, forgetting=1.0, seed=0):
    """Runs ``N_ENVS`` envs under random actions for ``steps`` vector steps,
    feeding every step's arrivals (summed over envs) to both channels'
    estimators; returns the final estimate and the obs channel's PMF after
    every step ``[steps, K + 1]``."""
    def run(key):
        k_reset, k_loop = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, N_ENVS))

        def step(carry, k):
            state, e = carry
            action = jax.random.uniform(k, (N_ENVS, env.action_size), minval=-1.0, maxval=1.0)
            state = jax.vmap(env.step)(state, action)
            e = est.update_channels(e, jnp.sum(state.info["obs_arrivals"], 0),
                                    jnp.sum(state.info["action_arrivals"], 0), forgetting)
            return (state, e), est.pmf(e.obs)

        (_, e), trace = jax.lax.scan(step, (state, est.init_channels(max_delay)),
                                     jax.random.split(k_loop, steps))
        return e, trace

    return jax.jit(run)(jax.random.PRNGKey(seed))


def folded(dist, k):
    return np.asarray(est.fold(np.asarray(dist.pmf), k))


# ---------------------------------------------------------------- estimator

def test_posterior_mean_and_forgetting_by_hand():
    s = est.init(3, prior=0.5)
    np.testing.assert_allclose(est.pmf(s), np.full(4, 0.25))
    s = est.update(s, jnp.array([0, 2, 1, 0, 3]), 1.0)  # delay 4 > K = 3: counted in bin 3
    np.testing.assert_allclose(s.counts, [0, 2, 1, 3])
    np.testing.assert_allclose(est.pmf(s), np.array([0.5, 2.5, 1.5, 3.5]) / 8.0, rtol=1e-6)
    s = est.update(s, jnp.array([1, 0]), 0.5)  # old counts halved, the new added; shorter padded
    np.testing.assert_allclose(s.counts, [1, 1, 0.5, 1.5])


def test_total_pmf_is_the_truncated_convolution_of_the_channels():
    rng = np.random.default_rng(0)
    k = 6
    for _ in range(5):
        p_o, p_a = rng.dirichlet(np.ones(k + 1)), rng.dirichlet(np.ones(k + 1))
        # a near-zero prior and huge counts: the posterior means are p_o and p_a
        s_o = est.EstimatorState(jnp.asarray(p_o * 1e6, jnp.float32), jnp.float32(1e-12))
        s_a = est.EstimatorState(jnp.asarray(p_a * 1e6, jnp.float32), jnp.float32(1e-12))
        want = np.zeros(k + 1)
        for i in range(k + 1):
            for j in range(k + 1):
                want[min(i + j, k)] += p_o[i] * p_a[j]
        np.testing.assert_allclose(est.total_pmf(s_o, s_a), want, rtol=1e-5, atol=1e-7)
        assert abs(float(jnp.sum(est.total_pmf(s_o, s_a))) - 1) < 1e-5


def test_estimator_is_jittable_and_vmaps_over_seeds():
    arrivals = jnp.asarray(np.random.default_rng(1).integers(0, 5, size=(3, 7)), jnp.int32)
    states = jax.vmap(lambda _: est.init(6))(jnp.arange(3))
    batched = jax.jit(jax.vmap(lambda s, a: est.pmf(est.update(s, a, 0.9))))(states, arrivals)
    for i in range(3):
        np.testing.assert_allclose(batched[i], est.pmf(est.update(est.init(6), arrivals[i], 0.9)),
                                   rtol=1e-6)


@pytest.mark.parametrize("bad, message", [
    (dict(max_delay=-1), "max_delay"), (dict(prior=0.0), "prior"), (dict(prior=-1.0), "prior"),
    (dict(forgetting=0.0), "forgetting"), (dict(forgetting=1.5), "forgetting"),
])
def test_bad_estimator_arguments_are_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        s = est.init(bad.get("max_delay", 3), bad.get("prior", 1.0))
        est.update(s, jnp.zeros(4), bad.get("forgetting", 1.0))


# ------------------------------------------------------- from the env itself

#: TV between the estimate and the sampling PMF after 3,000 steps of 8 envs
#: (24,000 packets): sampling noise is about 0.01-0.02 and the censoring at
#: episode ends (200-step episodes) under 0.01; an estimate one bin off (0.40
#: for gamma), or one that counts only the newest packet arriving (0.26), is far
#: above it.
TV_BOUND = 0.05


@pytest.mark.parametrize("obs_delay", ["gamma", "double_gaussian", "uniform:0:9"])
def test_posterior_mean_converges_to_the_sampling_pmf(obs_delay):
    env = envs.make("pendulum", obs_delay=obs_delay, action_delay="uniform:0:3")
    k = 12
    e, _ = measure(env, 3000, k)
    tv_obs = est.total_variation(est.pmf(e.obs), folded(delays.resolve(obs_delay), k))
    tv_act = est.total_variation(est.pmf(e.action), folded(delays.resolve("uniform:0:3"), k))
    assert tv_obs < TV_BOUND and tv_act < TV_BOUND, (tv_obs, tv_act)
    # the two channels convolved: the total-delay PMF the learner needs
    truth = folded(delays.convolve(delays.resolve(obs_delay), delays.resolve("uniform:0:3")), k)
    assert est.total_variation(est.total_pmf(e.obs, e.action), truth) < TV_BOUND


def test_delays_beyond_max_delay_count_in_the_last_offset():
    env = envs.make("pendulum", obs_delay="double_gaussian")  # delays 1..10
    e, _ = measure(env, 1500, 6)
    p = np.asarray(est.pmf(e.obs))
    want = folded(delays.get("double_gaussian"), 6)
    assert want[6] > 0.4  # P(d >= 6)
    assert est.total_variation(p, want) < TV_BOUND


#: After the switch, the estimate with forgetting 0.995 per step of 8 envs (a
#: memory of about 1,600 packets) is within this TV of the new delay by
#: SWITCH_WITHIN steps; the estimate that keeps every count is not.
SWITCH_TV, SWITCH_WITHIN = 0.12, 500


def test_forgetting_tracks_a_switch_of_the_observation_delay():
    before, after, at = "gamma", "double_gaussian", 1000
    env = envs.make("pendulum", obs_delay=before, obs_delay_switch=(at, after))
    k = 12
    new = folded(delays.get(after), k)
    tv = lambda trace: est.total_variation(np.asarray(trace), new)  # noqa: E731
    _, forgetting = measure(env, at + SWITCH_WITHIN, k, forgetting=0.995)
    _, keeping = measure(env, at + SWITCH_WITHIN, k, forgetting=1.0)
    old = est.total_variation(folded(delays.get(before), k), new)
    assert old > 0.5
    assert tv(forgetting)[at - 1] > 0.5  # it had learned the old delay
    assert tv(forgetting)[-1] < SWITCH_TV, tv(forgetting)[-1]
    assert tv(keeping)[-1] > 0.25, tv(keeping)[-1]


# ------------------------------------------------------------------ learner

@pytest.mark.parametrize("algo", ["dadac", "sac_vc"])
@pytest.mark.parametrize("estimator", [  # the cheap estimators: with the slow tests
    {}, pytest.param({"offset_samples": 2}, marks=pytest.mark.slow),
    pytest.param({"segment_length": 2}, marks=pytest.mark.slow)])
def test_estimated_model_with_the_true_pmf_reproduces_known(algo, estimator):
    cfg = LearnerConfig(algo=algo, hidden_sizes=(16,), batch_size=8, **estimator)
    known = learner_lib.make_learner(cfg, OBS, ACT, DELAY)
    guess = learner_lib.make_learner(
        dataclasses.replace(cfg, delay_model="estimated", max_delay=len(PMF) - 1), OBS, ACT)
    assert guess.window == known.window and known.pmf[0] == 0  # known skips offset 0
    batch = make_batch()
    if cfg.segment_length > 1:  # segments of 2 windows: one more position
        batch = jax.tree.map(lambda x: jnp.concatenate([x, x[:, :1]], 1)[:4], batch)
    key = jax.random.PRNGKey(0)
    s_known, s_guess = known.init(key), guess.init(key)
    np.testing.assert_allclose(s_guess.pmf, np.full(len(PMF), 1 / len(PMF)))  # the prior's mean
    s_guess = s_guess._replace(pmf=jnp.asarray(PMF, jnp.float32))
    up_known, up_guess = jax.jit(known.update), jax.jit(guess.update)
    for i in range(4):
        k = jax.random.fold_in(key, i)
        s_known, m_known = up_known(s_known, batch, k)
        s_guess, m_guess = up_guess(s_guess, batch, k)
        np.testing.assert_allclose(m_guess["critic_loss"], m_known["critic_loss"], rtol=1e-5)
    assert_trees_equal(s_guess._replace(pmf=None), s_known, exact=False, atol=1e-6)
    # and the PMF is data: another one changes the update, with no new program
    other = jnp.asarray([0.25, 0.25, 0.25, 0.25], jnp.float32)
    _, m_other = up_guess(s_guess._replace(pmf=other), batch, key)
    assert up_guess._cache_size() == 1
    assert not np.allclose(m_other["mean_target"], up_guess(s_guess, batch, key)[1]["mean_target"])


@pytest.mark.parametrize("changes, message", [
    (dict(delay_model="estimated"), "max_delay"),
    (dict(max_delay=5), "delay_model='estimated'"),
    (dict(delay_model="estimated", max_delay=5, algo="sac"), "sac"),
    (dict(delay_model="guessed"), "guessed"),
    (dict(delay_model="estimated", max_delay=-1), "max_delay"),
])
def test_learner_config_refuses_bad_delay_models(changes, message):
    with pytest.raises(ValueError, match=message):
        LearnerConfig(**changes)


# ------------------------------------------------------------------ trainer

ESTIMATED = ["--delay-model", "estimated", "--max-delay", "8"]


def tiny(**changes):
    learner = LearnerConfig(algo="dadac", hidden_sizes=(32, 32), batch_size=16,
                            delay_model="estimated", max_delay=8)
    base = train.TrainConfig(env="pendulum", obs_delay="gamma", learner=learner, num_envs=2,
                             total_steps=600, warmup_steps=100, replay_size=2_000,
                             chunk_steps=100, eval_every=0, checkpoint_every=0)
    return dataclasses.replace(base, **changes)


def test_a_lost_packet_counts_past_the_window():
    arrivals, lost = jnp.array([[0, 2, 1], [1, 0, 0]]), jnp.array([1, 0])
    got = est.with_lost(arrivals, lost, 4)  # padded to K + 1 = 5 bins, then the lost
    np.testing.assert_array_equal(got, [[0, 2, 1, 0, 0, 1], [1, 0, 0, 0, 0, 0]])
    s = est.update(est.init(4), got[0])
    np.testing.assert_array_equal(s.counts, [0, 2, 1, 0, 1])  # in the last bin, "K or later"
    assert est.with_lost(arrivals, None, 4) is arrivals
    # the known model's total: a pair with a lost packet counts as the largest delay
    config = train.TrainConfig(
        env="pendulum", obs_delay="gamma", action_delay="fixed:1", obs_loss=0.2, action_loss=0.1)
    q = 1 - 0.8 * 0.9
    expect = (1 - q) * np.convolve(delays.get("gamma").pmf, [0, 1])
    expect[-1] += q
    np.testing.assert_allclose(config.learner_delay().pmf, expect, atol=1e-6)
    assert config.learner_delay().max_delay == 7 and config.delays.obs == delays.get("gamma")


@pytest.mark.slow
@pytest.mark.parametrize("loss", [0.0, 0.2])
def test_trainer_estimates_inside_the_chunk_and_feeds_the_learner(loss):
    config = tiny(obs_loss=loss)
    init_fn, chunk_fn = train.make_train(config)
    run_chunk = jax.jit(chunk_fn)
    state = jax.jit(init_fn)()
    truth = folded(delays.get("gamma"), 8) * (1 - loss)
    truth[-1] += loss  # a lost packet: "K or later"
    tvs = []
    for _ in range(6):
        state, m = run_chunk(state)
        p = np.asarray(m.delay_pmf)  # [seeds, K + 1]
        # the learner's PMF is the estimate of the chunk's last iteration
        np.testing.assert_allclose(state.learner.pmf, p, rtol=1e-6)
        np.testing.assert_allclose(p, jax.vmap(est.total_pmf)(state.delay_estimate.obs,
                                                              state.delay_estimate.action))
        tvs.append(float(est.total_variation(p[0], truth)))
    assert run_chunk._cache_size() == 1
    # no action delay: every action packet arrives at once, so the total is the obs estimate
    action = np.asarray(state.delay_estimate.action.counts[0])
    assert action[0] == 600 and action[1:].sum() == 0  # 600 env steps per seed
    assert 560 < float(np.sum(state.delay_estimate.obs.counts)) <= 600  # a few in flight
    assert tvs[-1] < 0.1 and tvs[-1] < tvs[0], tvs


@pytest.fixture(scope="module")
def drifting_runs(tmp_path_factory):
    """From the command line, an estimated delay model over an observation
    delay that switches from gamma to fixed:3 at step 300: 400 steps straight,
    and 200 steps resumed in a fresh process to 400 (``(straight, split)``)."""
    root = tmp_path_factory.mktemp("drifting")
    straight, split = root / "straight", root / "split"
    flags = [*TINY_FLAGS, *ESTIMATED, "--delay-forgetting", "0.999",
             "--obs-delay-switch", "300:fixed:3"]
    # The first 200 steps and the straight run go through the command line's
    # main in this process (two process starts fewer); the resume is a fresh process.
    assert main(*flags, "--steps", "200", "--out", split) == 0  # compiles what the others read
    resumed = start_cli("--resume", str(split), "--steps", "400", "--no-progress")
    assert main(*flags, "--steps", "400", "--out", straight) == 0  # meanwhile
    finish(resumed)
    return straight, split


@pytest.mark.slow
def test_cli_logs_the_estimate_and_resumes_it_exactly(drifting_runs):
    straight, split = drifting_runs
    config = serialization.config_from_dict(json.load(open(straight / "config.json")))
    assert config.learner.delay_model == "estimated" and config.delay_forgetting == 0.999
    s1, a = load_state(straight, config)
    s2, b = load_state(split, config)
    assert s1 == s2 == 400 and a.delay_estimate is not None
    assert_trees_equal(a, b, exact=True)
    rows_a, rows_b = train_rows(straight), train_rows(split)
    assert rows_a == rows_b
    trains = [r for r in rows_a if r["kind"] == "train"]
    assert all({"delay_mean", "delay_tv", "true_delay_mean"} <= set(r) for r in trains)
    before = [r for r in trains if r["step"] < 300]
    assert before[-1]["delay_tv"] < before[0]["delay_tv"]
    # the truth logged is the delay in force from each row's step on: gamma, then fixed:3 from 300
    for r in trains:
        want = delays.get("gamma").mean if r["step"] < 300 else 3.0
        assert abs(r["true_delay_mean"] - want) < 1e-4, r
    assert trains[-1]["delay_mean"] > before[-1]["delay_mean"] + 0.05  # it moves toward 3


@pytest.mark.parametrize("args, message", [
    (["--delay-model", "estimated"], "--max-delay"),
    (["--delay-model", "estimated", "--max-delay", "-1"], "max_delay"),
    (["--max-delay", "5"], "--delay-model estimated"),
    (["--delay-model", "estimated", "--max-delay", "5", "--delay-forgetting", "0"], "forgetting"),
    (["--delay-model", "estimated", "--max-delay", "5", "--delay-forgetting", "1.5"],
     "forgetting"),
    (["--delay-model", "estimated", "--max-delay", "5", "--delay-prior", "0"], "prior"),
    (["--delay-model", "estimated", "--max-delay", "5", "--delay-prior", "-2"], "prior"),
    (["--delay-forgetting", "0.9"], "--delay-model estimated"),
    (["--delay-model", "estimated", "--max-delay", "5", "--algo", "sac"], "sac"),
    (["--delay-model", "estimated", "--max-delay", "5", "--assumed-delay", "gamma"],
     "--assumed-delay"),
    (["--obs-delay-switch", "20000"], "STEP:DELAY"),
    (["--obs-delay-switch=-5:gamma"], ">= 0"),
    (["--obs-delay-switch", "100:gauss"], "gauss"),
])
def test_cli_bad_delay_estimation_values_exit_2(args, message, capsys):
    from experiments import run
    assert message in cli_refusal(run.main, ["--env", "pendulum", *args, "--no-progress"], capsys)


def test_wrong_and_assumed_delays_reach_the_learner():
    config = tiny(learner=LearnerConfig(algo="dadac", hidden_sizes=(32, 32), batch_size=16),
                  obs_delay="double_gaussian", assumed_delay="gamma")
    c = train.build(config)
    np.testing.assert_allclose(c.learner.pmf, delays.get("gamma").pmf)
    np.testing.assert_allclose(c.env.total_delay.pmf, delays.get("double_gaussian").pmf)
    with pytest.raises(ConfigError, match="assumed_delay"):
        tiny(assumed_delay="gamma")


def test_the_embedding_doc_snippet_runs():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[2] / "docs" / "embedding.md").read_text()
    block = next(b for b in re.findall(r"```python\n(.*?)```", doc, flags=re.S)
                 if "delay_estimation" in b)
    env = envs.make("pendulum", obs_delay="double_gaussian", action_delay="fixed:1")
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
    for i in range(12):
        state = jax.vmap(env.step)(state, jnp.zeros((4, 1)))
    cfg = LearnerConfig(hidden_sizes=(16,), delay_model="estimated", max_delay=12)
    learner = learner_lib.make_learner(cfg, env.observation_size, env.action_size)
    ns = {"state": state, "ls": learner.init(jax.random.PRNGKey(1))}
    exec(compile(block, "embedding.md", "exec"), ns)
    pmf = np.asarray(ns["ls"].pmf)
    assert pmf.shape == (13,) and abs(pmf.sum() - 1) < 1e-5
    assert pmf[0] < pmf[2]  # counts arrived: no observation packet has delay 0, many 1-2 (+1)


@pytest.mark.slow
def test_trainer_forgets_per_env_step():
    """``delay_forgetting`` is per env step: with 2 envs a vector step weighs the
    old counts by F^2, so about 2 packets a step hold ``2 / (1 - F^2)`` counts."""
    config = tiny(delay_forgetting=0.99, total_steps=1200, chunk_steps=600)
    init_fn, chunk_fn = train.make_train(config)
    state, _ = jax.jit(chunk_fn)(jax.jit(init_fn)())
    steady = 2 / (1 - 0.99 ** 2)  # 100.5; per vector step it would be 2 / (1 - 0.99) = 200
    total = float(np.sum(state.delay_estimate.action.counts))  # no action delay: 2 a step
    assert abs(total - steady) < 1.0, total


def test_evaluation_runs_under_the_delay_in_force_at_its_step():
    from dadac_jax.training import evaluation

    env = envs.make("point", obs_delay="fixed:1", obs_delay_switch=(100, "fixed:4"))
    act = lambda params, state, key: jnp.zeros((state.obs.shape[0], 1))  # noqa: E731
    ages = {}
    for clock in (None, 60, 100):  # point's episodes end within 31 steps: 60 stays before
        _, traj = jax.jit(lambda k, c=clock: evaluation.run_episodes(
            env, act, None, k, 2, record=True, clock=c))(jax.random.PRNGKey(0))
        ages[clock] = int(np.max(np.where(traj.alive, traj.obs_age, 0)))
    assert ages == {None: 1, 60: 1, 100: 4}
    assert evaluation.episode_horizon(env) == env.episode_length + 4 + 2


@pytest.mark.slow
def test_a_drifting_run_evaluates_as_the_trainer_logged(drifting_runs, capsys):
    """After the switch the trainer evaluates under the new delay, and
    ``experiments.evaluate`` of that checkpoint reproduces its return."""
    from experiments import evaluate

    out = drifting_runs[0]
    logged = {r["step"]: r["return_mean"] for r in train_rows(out) if r["kind"] == "eval"}
    capsys.readouterr()
    assert evaluate.main([str(out), "--no-save"]) in (0, None)
    err = capsys.readouterr()
    assert "fixed:3 (the delay at step 400" in err.err
    assert "the trainer logged" in err.out + err.err
    # its own episodes' return (the line before the trainer's, which it quotes)
    assert re.search(r"seed 0 \(PRNG seed 0\): return (-?\d+\.\d) ±", err.out).group(1) == \
        f"{logged[400]:.1f}", err.out
    config = serialization.config_from_dict(json.load(open(out / "config.json")))
    env = config.make_env()  # 2 envs: env step 300 per seed is each env's 150th
    assert env.obs_delay_switch[0] == 150 and env.obs_delay_at(150).name == "fixed:3"
