"""Training on a Gymnasium env through the host loop
(dadac_jax.training.host_loop): the tiny pendulum run's settings on
Gymnasium's ``Pendulum-v1`` (numpy, fast), from the command line and from
Python. A run logs, evaluates and checkpoints as a compiled one does; the
same seed gives the same run; a resumed run restores the learner, replay,
keys and counters exactly and starts fresh episodes (the env's own state is
not saved), the same ones at every resume from one checkpoint; what a host
env cannot do is refused by name, exit 2, before anything compiles."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import signal

import jax
import numpy as np
import pytest

import gymnasium as gym

import dadac_jax
from dadac_jax.config import serialization
from dadac_jax.core.errors import ConfigError
from dadac_jax.runfiles import checkpoint
from dadac_jax.training import evaluation, host_loop
from tests.support.runs import (TINY_FLAGS, assert_trees_equal, flags_config, main, start_cli,
                                train_row_count, train_rows, wait_for_rows)

pytestmark = pytest.mark.xdist_group("test_host_loop")  # one xdist worker computes its module fixtures

FLAGS = [f if f != "pendulum" else "gym:Pendulum-v1" for f in TINY_FLAGS] + [
    "--eval-every", "300", "--checkpoint-every", "300"]  # the two newest kept: 300 and 600
STEPS, HALF = 600, 300


def gym_config(steps=STEPS):
    return flags_config(*FLAGS, "--steps", steps)


def restored(out, step):
    """The checkpoint of ``out`` at ``step``, restored into its config's host state."""
    config = serialization.config_from_dict(json.load(open(out / "config.json")))
    shape = host_loop.describe(config, host_loop.maker(config)).state_shape
    return checkpoint.restore(out / "checkpoints", step, shape)


@pytest.fixture(scope="module")
def gym_runs(tmp_path_factory):
    """``full``: 600 steps from the command line; ``half``: its first 300
    from Python; ``resumed``: two copies of ``half``, each resumed to 600, the
    second with its envs stepped in processes of their own (``async``)."""
    root = tmp_path_factory.mktemp("gym")
    assert main(*FLAGS, "--steps", STEPS, "--out", root / "full") == 0
    dadac_jax.train(None, gym_config(HALF), out=str(root / "half"), progress=False)
    resumed = []
    for name, vectorization in (("again_a", "sync"), ("again_b", "async")):
        shutil.copytree(root / "half", root / name)
        config = dataclasses.replace(gym_config(), vectorization=vectorization)
        with pytest.warns(UserWarning, match="its state is not saved: the resumed run starts "
                                             "fresh episodes at step 300"):
            _, params, _ = dadac_jax.train(None, config, out=str(root / name), resume=True,
                                           progress=False)
        resumed.append((root / name, params))
    return {"full": root / "full", "half": root / "half", "resumed": resumed}


@pytest.mark.slow
def test_a_gym_run_logs_evaluates_and_checkpoints_as_a_compiled_one(gym_runs):
    out = gym_runs["full"]
    rows = train_rows(out)
    config = json.load(open(out / "config.json"))
    assert config["env"] == "gym:Pendulum-v1"
    assert [r["step"] for r in rows if r["kind"] == "eval"] == [0, 300, 600]
    train = [r for r in rows if r["kind"] == "train"]
    assert [r["step"] for r in train] == list(range(50, STEPS + 1, 50))
    assert all(r.get("critic_loss") is None for r in train if r["step"] <= 100)  # warm-up
    assert all(np.isfinite(r["critic_loss"]) for r in train if r["step"] > 100)
    assert train[-1]["updates"] == STEPS - 100
    # Pendulum-v1's 200-step episodes end (their last packet arrives) and are counted
    assert sum(r["episodes"] for r in train) >= 2
    assert any(r["train_return"] is not None and r["train_return"] < 0 for r in train)
    assert checkpoint.list_steps(out / "checkpoints")[-1] == STEPS
    for name in ("train.csv", "eval.csv", "curve.png", "summary.md"):
        assert (out / name).is_file(), name


@pytest.mark.slow
def test_the_same_seed_gives_the_same_run_and_a_resume_restores_it_exactly(gym_runs):
    full, half = gym_runs["full"], gym_runs["half"]
    assert train_rows(half) == [r for r in train_rows(full) if r["step"] <= HALF]
    assert_trees_equal(restored(half, HALF), restored(full, HALF))
    (a, params_a), (b, params_b) = gym_runs["resumed"]
    # fresh episodes from the step resumed at: the same at every resume (its envs stepped in
    # this process or each in its own), not the uninterrupted ones
    assert train_rows(a) == train_rows(b)
    assert_trees_equal(params_a, params_b)
    assert_trees_equal(restored(a, STEPS), restored(b, STEPS))
    assert train_rows(a)[:len(train_rows(half))] == train_rows(half)
    after = [r for r in train_rows(a) if r["step"] > HALF]
    assert after != [r for r in train_rows(full) if r["step"] > HALF]


class Walk(gym.Env):
    """A 1-D reach: x <- x + 0.2 a, reward -|x - 1|, 20 steps."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = 0.0
        return np.array([self.x], np.float32), {}

    def step(self, action):
        self.x += 0.1 * float(action[0])
        return np.array([self.x], np.float32), -abs(self.x - 1.0), False, False, {}


def make_walk():
    return gym.wrappers.TimeLimit(Walk(), 20)


@pytest.mark.slow
def test_train_takes_a_callable_making_the_env_and_a_registered_env_object():
    config = dataclasses.replace(gym_config(200), eval_episodes=1)
    make_policy, params, rows = dadac_jax.train(make_walk, config, progress=False)
    assert jax.tree.leaves(params)[0].shape[0] == 1  # one seed
    policy = make_policy(jax.tree.map(lambda x: x[0], params))
    assert policy(np.zeros((1,), np.float32)).shape == (1,)
    assert [r["step"] for r in rows if r["kind"] == "eval"] == [0, 200]
    with pytest.raises(ConfigError, match="pass a callable that makes one"):
        dadac_jax.train(Walk(), config, progress=False)


@pytest.mark.parametrize("argv, says", [
    (["--env", "gym:Pendulm-v1"], "'Pendulm-v1' is not a registered Gymnasium id; closest: "
                                  "Pendulum-v1"),  # (argparse's own exit 2)
    (["--env", "gym:CartPole-v1"], r"action space Discrete\(2\) is not a flat Box"),
    (["--env", "gym:Pendulum-v1", "--distributed"], "steps on the host: --distributed runs take "
                                                    "the compiled envs only"),
    (["--env", "gym:Pendulum-v1", "--obs-delay-switch", "100:fixed:2"],
     "drifts the delay inside the compiled env"),
])
def test_what_a_host_env_cannot_do_is_refused_by_name_before_anything_compiles(argv, says, capsys,
                                                                              tmp_path):
    assert main(*argv, "--steps", 200, "--no-progress", "--out", tmp_path / "run") == 2
    err = capsys.readouterr().err
    assert re.search(says, err), err
    assert "Traceback" not in err and not (tmp_path / "run" / "checkpoints").exists()


@pytest.mark.slow
def test_kill_9_and_ctrl_c_leave_a_checkpoint_the_run_resumes_from_to_the_end(tmp_path):
    """As a user meets them, from the command line: a run killed with SIGKILL
    resumes from its newest checkpoint; the resumed run, interrupted with
    SIGINT in the middle of a chunk, saves its last completed chunk at once
    and exits 130; resumed again, it ends at its budget."""
    out = tmp_path / "run"
    flags = [*FLAGS, "--checkpoint-every", 100, "--eval-every", 0, "--no-progress"]
    proc = start_cli(*flags, "--steps", 10**6, "--out", out)
    wait_for_rows(out, 5, proc)  # 250 steps: past the checkpoints at 100 and 200
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    kept = checkpoint.list_steps(out / "checkpoints")
    assert kept and kept[-1] >= 100
    proc = start_cli("--resume", out, "--steps", 10**6, "--chunk-steps", 2000, "--no-progress")
    rows = train_row_count(out)
    wait_for_rows(out, rows + 1, proc)  # a 2000-step chunk done, the next in flight
    done = [r["step"] for r in train_rows(out) if r["kind"] == "train"][-1]
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-3000:]
    assert "starts fresh episodes" in err
    saved = checkpoint.list_steps(out / "checkpoints")[-1]
    assert saved == done  # the chunk in flight was not finished nor saved
    assert f"interrupted: checkpoint saved at step {saved}" in err
    assert main("--resume", out, "--steps", saved + 100, "--chunk-steps", 50, "--no-progress") == 0
    assert checkpoint.list_steps(out / "checkpoints")[-1] == saved + 100


@pytest.mark.slow
def test_evaluate_and_load_policy_reproduce_the_trainers_evaluation(gym_runs, capsys):
    """``experiments.evaluate`` of a Gymnasium run runs the trainer's own
    episodes (the same env seeds from the same keys): the logged return; and
    ``load_policy``'s policy steps the env of ``Policy.make_env`` by hand to
    the same return."""
    from experiments import evaluate

    out = gym_runs["full"]
    logged = [r for r in train_rows(out) if r["kind"] == "eval" and r["step"] == STEPS][0]
    assert evaluate.main([str(out), "--no-save"]) == 0
    stdout = capsys.readouterr().out
    shown = float(re.search(r"seed 0 \(PRNG seed \d+\): return (-?\d+\.\d)", stdout).group(1))
    assert shown == pytest.approx(logged["returns"][0], abs=0.06)
    assert "the trainer logged" in stdout

    policy = dadac_jax.load_policy(out)
    assert policy.step == STEPS and policy.env_name == "gym:Pendulum-v1"
    env = policy.make_env()
    key = evaluation.evaluation_keys(policy.config.seed, STEPS, policy.config.seeds)[0]
    seeds = host_loop.episode_seeds(key, policy.config.eval_episodes)
    returns = []
    for s in seeds:
        obs, info = env.reset(seed=s)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(np.asarray(policy.act(obs, info)))
            total, done = total + reward, terminated or truncated
        returns.append(total)
    assert np.mean(returns) == pytest.approx(logged["returns"][0], rel=1e-4)
    with pytest.raises(SystemExit):
        evaluate.main([str(out), "--render", "x.png"])
    assert "renders to a video of its frames (.gif" in capsys.readouterr().err


@pytest.mark.slow
def test_evaluate_renders_the_first_episode_as_a_gif_with_the_ages(gym_runs, capsys, tmp_path):
    """``--render ep.gif`` plays the evaluation's first episode again on an
    env that renders: the same return, one frame per step it was alive (the
    reset's and each step's but the last), the ages drawn on each."""
    from PIL import Image

    from experiments import evaluate

    out, gif = gym_runs["full"], tmp_path / "ep.gif"
    assert evaluate.main([str(out), "--episodes", "1", "--seeds", "0", "--no-save",
                          "--render", str(gif)]) == 0
    stdout = capsys.readouterr().out
    shown = float(re.search(r"seed 0 \(PRNG seed \d+\): return (-?\d+\.\d+)", stdout).group(1))
    wrote = re.search(r"(\d+) steps, return (-?\d+\.\d)", stdout)
    assert float(wrote.group(2)) == pytest.approx(shown, abs=0.06)
    longest = 200 + gym_config().total_delay().max_delay  # the last packet's delay after 200 steps
    with Image.open(gif) as img:
        # one frame per agent step of the episode: the reset's, then each step's but the last
        assert img.n_frames == int(wrote.group(1)) and 200 <= img.n_frames <= longest
        assert max(img.size) <= 360
        frames = []
        for i in range(img.n_frames):
            img.seek(i)
            frames.append(np.asarray(img.convert("RGB")).astype(int))

    def age_bar(frame):  # blue pixels in the observation age's row of the banner
        band = frame[3:15, 90:]
        return int(np.sum((band[..., 2] > 140) & (band[..., 0] < 90)))

    bars = [age_bar(f) for f in frames]
    assert bars[0] == 0  # at the reset the observation is fresh: age 0, no bar
    assert max(bars) > 0  # under the run's delay the age grows: a bar
    assert all((f[40:] != 255).any() for f in frames[:3])  # the scene below the banner
