"""Gymnasium's MuJoCo tasks on the host: ``gym:Hopper-v4`` delayed by the
library's wrapper (observations exactly the true ones a fixed delay late,
the simulator's termination reaching the agent that delay later, the
rescaled action reaching MuJoCo's controls) and trained from the command
line on a tiny budget."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gymnasium.envs.mujoco")

from dadac_envs import host  # noqa: E402
from tests.support.runs import TINY_FLAGS, main, train_rows  # noqa: E402

LAG = 2


def test_hopper_under_a_fixed_delay_sees_the_truth_lag_steps_late_and_ends_then():
    make = lambda: host.make_simulator("gym:Hopper-v4")  # noqa: E731
    envs = host.HostEnvs(make, 1, f"fixed:{LAG}", name="gym:Hopper-v4")
    assert (envs.observation_size, envs.action_size, envs.episode_length) == (11, 3, 1000)
    rng = np.random.default_rng(0)
    obs, info = envs.reset([5])
    true = [info["true_obs"][0]]
    delivered = [obs[0]]
    sim_end = agent_end = None
    for t in range(1000):
        obs, reward, done, info = envs.step(rng.uniform(-1, 1, (1, 3)).astype(np.float32))
        if done[0]:
            agent_end = t
            break
        true.append(info["true_obs"][0])
        delivered.append(obs[0])
        if sim_end is None and info["env_terminated"][0] > 0:
            sim_end = t
    envs.close()
    assert sim_end is not None and agent_end == sim_end + LAG  # Hopper falls under random actions
    for t in range(LAG, len(delivered)):
        np.testing.assert_array_equal(delivered[t], true[t - LAG])
    for t in range(LAG):  # before the first packet arrives, the reset's observation is held
        np.testing.assert_array_equal(delivered[t], true[0])


def test_the_rescaled_action_reaches_mujocos_controls():
    env = host.delayed_env(lambda: host.make_simulator("gym:Hopper-v4"), None)
    env.reset(seed=0)
    env.step(np.array([1.0, -1.0, 0.0], np.float32))
    ctrl = env.unwrapped.data.ctrl
    low, high = env.unwrapped.action_space.low, env.unwrapped.action_space.high
    np.testing.assert_allclose(ctrl, [high[0], low[1], (low[2] + high[2]) / 2], atol=1e-6)
    env.close()


@pytest.mark.slow
def test_a_tiny_run_on_gym_hopper_trains_and_evaluates(tmp_path):
    flags = [f if f != "pendulum" else "gym:Hopper-v4" for f in TINY_FLAGS]
    assert main(*flags, "--steps", "300", "--out", tmp_path / "run") == 0
    rows = train_rows(tmp_path / "run")
    evals = [r for r in rows if r["kind"] == "eval"]
    trains = [r for r in rows if r["kind"] == "train" and r["updates"] > 0]
    assert [r["step"] for r in evals] == [0, 200, 300] and trains
    assert all(np.isfinite(r["return_mean"]) for r in evals)
    assert all(np.isfinite(r["critic_loss"]) for r in trains if "critic_loss" in r)
    assert (tmp_path / "run" / "checkpoints").is_dir()
