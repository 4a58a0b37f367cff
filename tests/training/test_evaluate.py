"""After training: load_policy, experiments.evaluate (and --render), the
step-0 evaluation, the learning-phase rates and the ETA."""

import base64
import dataclasses
import json
import re
import zlib

import jax
import numpy as np
import pytest

import dadac_jax
from dadac_jax.runfiles import checkpoint
from dadac_jax.core import delays
from dadac_jax.training import evaluation, trainer as train
from dadac_jax import policy
from dadac_jax.core.errors import CheckpointError, ConfigError
from dadac_jax.agent.learner_config import LearnerConfig
from dadac_jax.runfiles.progress import Throughput
from dadac_jax.runfiles.run_log import read_rows
from experiments import evaluate as evaluate_cli
from tests.support.runs import tiny_config

pytestmark = pytest.mark.xdist_group("test_evaluate")  # one xdist worker computes its module fixtures


def small_config(**changes) -> train.TrainConfig:
    """The tiny pendulum run with 2 seeds (PRNG seeds 7 and 8) for 600 steps,
    evaluated over 3 episodes and saved every 300 (its chunk program is the
    one of every 2-seed tiny run: ``tests/training/test_train.py`` runs it too)."""
    return tiny_config(**{**dict(total_steps=600, eval_every=300, eval_episodes=3,
                                 checkpoint_every=300, seeds=2, seed=7), **changes})


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "pendulum"
    config = small_config()
    train.train(config.env, config, out=str(out), progress=False)
    return out, config


def logged_evals(out):
    return {r["step"]: r for r in read_rows(out) if r["kind"] == "eval"}


def episodes_of(pol, env, step, seeds, episodes):
    keys = evaluation.evaluation_keys(pol.config.seed, step, seeds)
    act = lambda params, state, key: pol(state, key)  # noqa: E731
    return np.asarray(jax.jit(lambda k: evaluation.run_episodes(env, act, None, k, episodes))(
        keys[pol.seed]))


@pytest.mark.slow
def test_load_policy_reproduces_the_final_logged_evaluation(pendulum_run):
    out, config = pendulum_run
    final = logged_evals(out)[config.total_steps]
    assert "load_policy" in dadac_jax.__all__ and dadac_jax.load_policy is policy.load_policy
    for seed in range(config.seeds):
        pol = dadac_jax.load_policy(out, seed=seed)
        assert (pol.env_name, pol.step, pol.seed) == ("pendulum", config.total_steps, seed)
        assert checkpoint.config_differences(pol.config.to_dict(), config.to_dict()) == []
        assert pol.delay.obs == delays.resolve("gamma") and pol.delay.action.max_delay == 0
        assert pol.delay.total == config.total_delay()
        returns = episodes_of(pol, pol.make_env(), pol.step, config.seeds, config.eval_episodes)
        np.testing.assert_allclose(returns.mean(), final["returns"][seed], rtol=1e-6)


@pytest.mark.slow
def test_policy_acts_on_single_and_batched_states_and_jits(pendulum_run):
    out, _ = pendulum_run
    pol = dadac_jax.load_policy(out, seed=1)
    env = pol.make_env()
    one = env.reset(jax.random.PRNGKey(3))
    batch = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(3), 4))
    a, b = pol(one), jax.jit(pol)(batch)
    assert a.shape == (1,) and b.shape == (4, 1)
    expected = pol.learner.act(pol.params, one.obs, jax.random.PRNGKey(0), deterministic=True)
    np.testing.assert_allclose(a, expected, rtol=1e-6)
    sampled = dadac_jax.load_policy(out, seed=1, deterministic=False)
    draws = {float(sampled(one, jax.random.PRNGKey(k))[0]) for k in range(4)}
    assert len(draws) == 4  # a sampling policy uses its key


@pytest.mark.slow
def test_load_policy_step_and_errors(pendulum_run, tmp_path):
    out, config = pendulum_run
    assert checkpoint.list_steps(out / "checkpoints") == [300, 600]
    old, new = dadac_jax.load_policy(out, step=300), dadac_jax.load_policy(out)
    assert old.step == 300 and new.step == 600
    assert not np.allclose(jax.tree.leaves(old.params)[0], jax.tree.leaves(new.params)[0])
    with pytest.raises(CheckpointError, match=r"no checkpoint of step 450 .* it has 300, 600"):
        dadac_jax.load_policy(out, step=450)
    with pytest.raises(ConfigError, match=r"seed 2: .* seeds 0 \.\. 1 \(PRNG seeds 7 \.\. 8\)"):
        dadac_jax.load_policy(out, seed=2)
    with pytest.raises(CheckpointError, match="no such run directory"):
        dadac_jax.load_policy(tmp_path / "nothing")
    with pytest.raises(CheckpointError, match="holds no checkpoint .*not a run directory"):
        dadac_jax.load_policy(tmp_path)


@pytest.mark.slow
def test_restore_part_reads_the_learner_only_and_equals_a_full_restore(pendulum_run):
    out, config = pendulum_run
    init, _ = train.make_train(config)
    like = jax.eval_shape(init)
    full = checkpoint.restore(out / "checkpoints", 600, like)
    part = checkpoint.restore_part(out / "checkpoints", 600, like, lambda s: s.learner)
    assert jax.tree.structure(part) == jax.tree.structure(full.learner)
    for x, y in zip(jax.tree.leaves(part), jax.tree.leaves(full.learner)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.slow
def test_training_evaluates_the_untrained_policy_at_step_0(pendulum_run):
    out, config = pendulum_run
    evals = logged_evals(out)
    assert sorted(evals) == [0, 300, 600]
    progs = train.compile_programs(config)  # the run's programs, read back from the caches
    learner_states = progs.init().learner  # what the run started from (same keys)
    returns = progs.evaluate(learner_states, jax.random.fold_in(jax.random.PRNGKey(config.seed), 0))
    np.testing.assert_allclose(np.asarray(returns).mean(axis=1), evals[0]["returns"], rtol=1e-6)


@pytest.mark.slow
def test_train_rows_say_their_phase_and_learning_rates(pendulum_run):
    out, config = pendulum_run
    rows = [r for r in read_rows(out) if r["kind"] == "train"]
    phases = [r["phase"] for r in rows]
    assert phases[:2] == ["warmup", "warmup"] and set(phases[2:]) == {"learning"}
    assert all(r["updates_per_s"] == 0 for r in rows[:2])
    assert all(r["updates_per_s"] > 0 for r in rows[2:])


def test_throughput_eta_uses_each_phase_rate():
    t = Throughput(warmup_steps=1000, total_steps=11_000)
    for start in range(0, 1000, 250):  # warm-up: 250 steps in 0.01 s
        t.add_chunk(start, start + 250, 0.01)
    assert t.rate("warmup") == pytest.approx(25_000)
    assert t.eta(1000) is None  # learning not measured yet: no made-up figure
    t.add_chunk(900, 1100, 1.0)  # straddles the switch: counted in neither phase
    t.add_chunk(1100, 1350, 10.0)  # learning: 25 steps/s
    assert t.rate("learning") == pytest.approx(25.0)
    # The average rate so far (1350 steps in 11.04 s) would say ~79 s; learning's says 386 s.
    assert t.eta(1350) == pytest.approx((11_000 - 1350) / 25.0)
    t.add_host("eval", 30.0)  # the first evaluation compiles
    t.add_host("eval", 2.0)
    t.add_host("eval", 4.0)
    assert t.eta(1350, {"eval": 5}) == pytest.approx((11_000 - 1350) / 25.0 + 5 * 3.0)
    early = Throughput(warmup_steps=1000, total_steps=2000)
    early.add_chunk(0, 1000, 0.1)
    early.add_chunk(1000, 1100, 10.0)
    assert early.eta(500) == pytest.approx(500 / 10_000 + 1000 / 10.0)


def run_evaluate(capsys, *args):
    code = evaluate_cli.main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.slow
def test_evaluate_cli_reproduces_training_and_tests_other_delays(pendulum_run, capsys, tmp_path):
    out, config = pendulum_run
    final = logged_evals(out)[config.total_steps]
    (out / "evaluate.json").unlink(missing_ok=True)
    code, stdout, _ = run_evaluate(capsys, out)
    assert code == 0
    saved = json.loads((out / "evaluate.json").read_text())["evaluations"]
    assert len(saved) == 1 and saved[0]["step"] == 600 and saved[0]["seeds"] == [0, 1]
    np.testing.assert_allclose(saved[0]["seed_means"], final["returns"], rtol=1e-6)
    assert np.shape(saved[0]["returns"]) == (2, config.eval_episodes)
    for seed in (0, 1):
        assert re.search(rf"seed {seed} \(PRNG seed {7 + seed}\): return -?\d+\.\d ± \d+\.\d", stdout)
    assert "over 2 seeds:" in stdout and "the trainer logged" in stdout

    png = tmp_path / "trajectory.png"
    code, stdout, _ = run_evaluate(capsys, out, "--obs-delay", "double_gaussian", "--seeds", "1",
                                   "--episodes", "2", "--render", png)
    assert code == 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    saved = json.loads((out / "evaluate.json").read_text())["evaluations"]
    other = saved[-1]
    assert len(saved) == 2 and other["obs_delay"] == "double_gaussian" and other["seeds"] == [1]
    assert other["trained_obs_delay"] == "gamma" and other["logged_seed_means"] is None
    assert "over 2 seeds" not in stdout and "±" in stdout  # one seed: no spread over seeds
    assert other["render"]["return"] == pytest.approx(other["returns"][0][0])
    # The same policy under double_gaussian, episode by episode, by hand:
    pol = dadac_jax.load_policy(out, seed=1)
    by_hand = episodes_of(pol, pol.make_env(obs_delay="double_gaussian"), 600, 2, 2)
    np.testing.assert_allclose(other["returns"][0], by_hand, rtol=1e-6)
    assert not np.allclose(other["seed_means"][0], final["returns"][1])

    code, _, _ = run_evaluate(capsys, out)  # the same setting again replaces its entry
    assert code == 0 and len(json.loads((out / "evaluate.json").read_text())["evaluations"]) == 2


@pytest.mark.slow
@pytest.mark.parametrize("args, message", [
    (["--seeds", "0,4"], "--seeds 0,4: the run has seeds 0 .. 1"),
    (["--obs-delay", "gama"], "--obs-delay 'gama': unknown delay 'gama'"),
    (["--episodes", "0"], "--episodes must be a positive integer"),
    (["--render", "x.avi"], "give a file ending .html (MJX tasks), .png"),
    (["--render", "x.html"], "pendulum renders to a trajectory plot (.png)"),
    (["--render", "x.gif"], "pendulum renders to a trajectory plot (.png)"),
    (["--step", "450"], "no checkpoint of step 450"),
])
def test_evaluate_cli_bad_values_exit_2(pendulum_run, capsys, args, message):
    out, _ = pendulum_run
    try:
        code = evaluate_cli.main([str(out), *args])
    except SystemExit as e:
        code = e.code
    assert code == 2
    assert message in capsys.readouterr().err


def test_policy_env_keeps_the_trained_action_history():
    config = small_config(algo="state_aug_mlp", seeds=1)
    c = train.build(config)
    learner_state = c.learner.init(jax.random.PRNGKey(0))
    pol = policy.Policy(config=config, seed=0, step=0, params=learner_state.params,
                        learner=c.learner)
    trained_k = config.total_delay().max_delay
    assert c.learner.action_history == trained_k > 0
    longer = pol.make_env(obs_delay="fixed:20")  # a longer delay: still the K actions it reads
    assert longer.action_history == trained_k
    state = longer.reset(jax.random.PRNGKey(1))
    assert pol(state).shape == (1,)
    bare = policy.make_env(config, c.learner, action_history=0)
    with pytest.raises(ValueError, match=f"last {trained_k} actions sent.*action_history"):
        pol(bare.reset(jax.random.PRNGKey(1)))


@pytest.fixture(scope="module")
def hopper_run_dir(tmp_path_factory):
    """A hopper run directory as a run interrupted before its first chunk
    leaves it (config.json and the step-0 checkpoint of its initial state):
    the one MJX task here, compiled for its reset only."""
    out = tmp_path_factory.mktemp("mjx") / "hopper"
    learner = LearnerConfig(hidden_sizes=(32, 32), batch_size=16)
    config = train.TrainConfig(env="hopper", obs_delay="fixed:2", learner=learner, total_steps=200,
                               warmup_steps=200, replay_size=200, episode_length=20, eval_every=0)
    init, _ = train.make_train(config)
    state = jax.jit(init)()
    checkpoint.save(out / "checkpoints", 0, state, {"config": config.to_dict()})
    (out / "config.json").write_text(json.dumps(config.to_dict()))
    return out, config


@pytest.mark.slow
def test_evaluate_renders_an_mjx_episode_as_html(hopper_run_dir, capsys, tmp_path):
    out, config = hopper_run_dir
    page_path = tmp_path / "hopper.html"
    code, stdout, _ = run_evaluate(capsys, out, "--episodes", "1", "--render", page_path,
                                   "--no-save")
    assert code == 0 and not (out / "evaluate.json").exists()
    page = page_path.read_text()
    assert "<title>dadac on hopper, seed 0, step 0 obs delay fixed:2" in page
    assert "age of the observation acted on: mean" in page
    system = json.loads(zlib.decompress(base64.b64decode(
        re.search(r'var system = "([^"]+)"', page).group(1))))
    frames = system["states"]["x"]
    steps = int(re.search(r"wrote .*hopper.html: episode 0 of seed 0, (\d+) steps", stdout).group(1))
    assert len(frames) == steps and 1 < steps <= config.episode_length + 2 + 2
    positions = np.array([f["pos"] for f in frames])  # [T, bodies, 3]
    assert positions.shape[1:] == (len(system["link_names"]), 3)
    assert np.abs(np.diff(positions, axis=0)).max() > 1e-4  # the hopper moves
    age = re.search(r"mean ([\d.]+), max (\d+) steps", page)
    assert int(age.group(2)) == 2  # fixed:2: after the first steps every observation is 2 old


@pytest.mark.slow
def test_summary_reports_learning_rates_apart_and_no_spread_for_one_seed(pendulum_run):
    from experiments import run as run_cli

    out, config = pendulum_run
    rows = read_rows(out)
    table = run_cli.summary_table(config, rows, wall=12.0)
    header, _, line = table.splitlines()
    cells = dict(zip([c.strip() for c in header.strip("|").split("|")],
                     [c.strip() for c in line.strip("|").split("|")]))
    learning = [r for r in rows if r["kind"] == "train" and r["phase"] == "learning"]
    warm = [r for r in rows if r["kind"] == "train" and r["phase"] == "warmup"]
    seconds = sum(r["seconds"] for r in learning)
    steps = sum(r["steps_per_s"] * r["seconds"] for r in learning)
    assert float(cells["learning env steps/s"]) == pytest.approx(steps / seconds, abs=0.5)
    updates = (learning[-1]["updates"] - warm[-1]["updates"]) * config.seeds
    assert float(cells["updates/s"]) == pytest.approx(updates / seconds, abs=0.5)
    assert float(cells["warm-up env steps/s"]) > float(cells["learning env steps/s"])
    final = logged_evals(out)[600]
    assert cells["final eval (mean ± std over seeds)"] == (
        f"{final['return_mean']:.1f} ± {final['return_std']:.1f}")

    one = dataclasses.replace(config, seeds=1)
    one_rows = [dict(r, returns=r["returns"][:1], return_mean=r["returns"][0], return_std=0.0)
                if r["kind"] == "eval" else r for r in rows]
    table = run_cli.summary_table(one, one_rows, wall=12.0)
    assert "±" not in table and f"| {final['returns'][0]:.1f} |" in table
