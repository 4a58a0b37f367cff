"""The end-to-end trainer: determinism, resume equality, seeds, devices, CLI."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from dadac_jax.runfiles import checkpoint
from dadac_jax.config import presets
from dadac_jax.config import serialization
from dadac_jax.training import trainer as train
from dadac_jax.agent.learner import LearnerConfig

ROOT = Path(__file__).resolve().parents[2]

TINY_FLAGS = ["--env", "pendulum", "--delay", "gamma", "--preset", "fast", "--hidden", "32,32",
              "--batch-size", "16", "--num-envs", "2", "--warmup", "100", "--chunk-steps", "50",
              "--eval-every", "200", "--eval-episodes", "2", "--checkpoint-every", "200",
              "--no-progress"]


def tiny_config(**changes) -> train.TrainConfig:
    learner = LearnerConfig(algo=changes.pop("algo", "dadac"), hidden_sizes=(32, 32), batch_size=16,
                            critic_lr=1e-3, actor_lr=1e-3, alpha_lr=1e-3)
    base = train.TrainConfig(env="pendulum", obs_delay="gamma", learner=learner, num_envs=2,
                             total_steps=400, warmup_steps=100, replay_size=2_000, chunk_steps=50,
                             eval_every=200, eval_episodes=2, checkpoint_every=200)
    return dataclasses.replace(base, **changes)


def run_cli(*args, env=None, check=True):
    full_env = dict(os.environ, **(env or {}))
    proc = subprocess.run([sys.executable, "-m", "experiments.run", *args], cwd=ROOT,
                          capture_output=True, text=True, env=full_env, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr[-4000:]}")
    return proc


def cli_refusal(main, argv, capsys) -> str:
    """Runs a command line's ``main(argv)`` in-process, checks it exits 2
    (argparse's error exit), and returns what it printed on stderr."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    return capsys.readouterr().err


def train_rows(out: Path):
    rows = [json.loads(line) for line in open(out / "metrics.jsonl")]
    drop = {"steps_per_s", "updates_per_s", "seconds"}
    return [{k: v for k, v in r.items() if k not in drop} for r in rows]


def load_state(out: Path, config: train.TrainConfig):
    init, _ = train.make_train(config)
    like = jax.eval_shape(init)
    step = checkpoint.latest(out / "checkpoints")
    return step, checkpoint.restore(out / "checkpoints", step, like)


def assert_trees_equal(a, b, exact=True, atol=0.0):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        if exact:
            np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=atol)


def test_cli_end_to_end_writes_run_directory(tmp_path):
    out = tmp_path / "run"
    proc = run_cli(*TINY_FLAGS, "--steps", "400", "--out", str(out))
    for name in ("config.json", "train.csv", "eval.csv", "metrics.jsonl", "curve.png", "summary.md"):
        assert (out / name).is_file(), name
    assert any((out / "tb").iterdir())
    assert checkpoint.latest(out / "checkpoints") == 400
    evals = [r for r in train_rows(out) if r["kind"] == "eval"]
    assert [r["step"] for r in evals] == [0, 200, 400]  # 0: the untrained policy
    assert "| dadac | pendulum | gamma |" in proc.stdout
    config = json.load(open(out / "config.json"))
    assert config["num_envs"] == 2 and config["learner"]["hidden_sizes"] == [32, 32]


def test_resume_in_fresh_process_is_bitwise_equal(tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    # A replay smaller than half the run: both runs size it alike and the ring wraps.
    run_cli(*TINY_FLAGS, "--replay-size", "160", "--steps", "400", "--out", str(straight))
    run_cli(*TINY_FLAGS, "--replay-size", "160", "--steps", "200", "--out", str(split))
    assert checkpoint.latest(split / "checkpoints") == 200
    run_cli("--resume", str(split), "--steps", "400", "--no-progress")
    config = serialization.config_from_dict(json.load(open(straight / "config.json")))
    s1, a = load_state(straight, config)
    s2, b = load_state(split, config)
    assert s1 == s2 == 400
    assert int(a.updates) > 0
    assert_trees_equal(a, b, exact=True)
    rows_a, rows_b = train_rows(straight), train_rows(split)
    assert rows_a == rows_b


def test_resume_refuses_other_config(tmp_path):
    out = tmp_path / "run"
    run_cli(*TINY_FLAGS, "--steps", "200", "--out", str(out))
    proc = run_cli("--resume", str(out), "--algo", "sac", "--no-progress", check=False)
    assert proc.returncode == 2
    assert "learner.algo" in proc.stderr and "'dadac'" in proc.stderr and "'sac'" in proc.stderr
    proc = run_cli("--resume", str(tmp_path / "nowhere"), check=False)
    assert proc.returncode == 2 and "config.json" in proc.stderr


@pytest.mark.parametrize("args, message", [
    (["--env", "nosuchenv"], "nosuchenv"),
    (["--algo", "ppo"], "ppo"),
    (["--delay", "gauss"], "gauss"),
    (["--obs-delay", "fixed:-1"], "fixed:-1"),
    (["--steps", "0"], "total_steps"),
    (["--steps", "ten"], "ten"),
    (["--warmup-actions", "random"], "random"),
    (["--log-std-max", "-30"], "log_std_min"),
    (["--target-policy-tau", "0.1"], "target_policy is False"),
    (["--utd", "0.3"], "utd"),
    (["--discount-mode", "half"], "half"),
    (["--hidden", "64,x"], "64,x"),
    (["--preset", "huge"], "huge"),
    (["--lr", "0"], "critic_lr"),
    (["--algo", "bpql", "--bpql-delay", "-2"], "bpql_delay"),
    (["--matmul-dtype", "float16"], "float16"),
])
def test_cli_bad_values_exit_2_with_message(args, message, capsys):
    from experiments import run
    assert message in cli_refusal(run.main, ["--env", "pendulum", *args, "--no-progress"], capsys)


def test_cli_bad_value_in_subprocess_has_no_traceback():
    proc = run_cli("--env", "pendulum", "--delay", "gauss", check=False)
    assert proc.returncode == 2
    assert "unknown delay 'gauss'" in proc.stderr and "double_gaussian" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_replay_that_cannot_fit_is_refused_up_front():
    config = tiny_config(seeds=8, num_envs=16, total_steps=10**9, replay_size=10**9)
    components = train.build(config)
    init, _ = train.make_train(config)
    with pytest.raises(MemoryError, match=r"GiB .*B/transition"):
        train.check_memory(components, jax.eval_shape(init))


def test_memory_estimate_counts_delay_queues_windows_and_eval_envs():
    """Everything that grows with the config, not only the replay: a longer
    delay grows the env queues (and the sampled windows) with the same replay."""
    def estimate(**changes):
        config = tiny_config(**changes)
        init, _ = train.make_train(config)
        return train.memory_estimate(train.build(config), jax.eval_shape(init))
    short, long = estimate(obs_delay="fixed:1"), estimate(obs_delay="fixed:150")
    obs_bytes = 3 * 4  # pendulum observation, float32
    key = "training state x2 (replay, env delay queues, learner)"
    # the observation queue alone: 2 states x 2 envs x 149 more slots
    assert long[key] - short[key] >= 2 * 2 * 149 * obs_bytes
    assert long["sampled windows"] == short["sampled windows"] * 151 // 2
    assert estimate(eval_episodes=4)["evaluation envs"] == 2 * estimate(eval_episodes=2)["evaluation envs"]


_COMPILED = {}


def _run_chunks(config, chunks=6):
    """Runs ``chunks`` chunks; programs are shared by configs that differ only in seed."""
    key = dataclasses.replace(config, seed=0)
    if key not in _COMPILED:
        init, run_chunk = train.make_train(key)
        _COMPILED[key] = (jax.jit(init), jax.jit(run_chunk))
    init, run = _COMPILED[key]
    keys = jax.numpy.stack([jax.random.PRNGKey(config.seed + s) for s in range(config.seeds)])
    state = init(keys)
    out = []
    for _ in range(chunks):
        state, m = run(state)
        out.append(jax.device_get(m))
    return state, out


def test_same_seed_gives_identical_metrics():
    config = tiny_config()
    s1, m1 = _run_chunks(config)
    s2, m2 = _run_chunks(config)
    assert int(s1.updates) > 0
    assert_trees_equal(m1, m2, exact=True)
    assert_trees_equal(s1.learner, s2.learner, exact=True)
    _, m3 = _run_chunks(tiny_config(seed=5))
    assert not np.allclose(m1[-1].learner["critic_loss"], m3[-1].learner["critic_loss"])


def test_two_seeds_equal_two_single_seed_runs():
    both, _ = _run_chunks(tiny_config(seeds=2, seed=3))
    for s in (0, 1):
        single, _ = _run_chunks(tiny_config(seeds=1, seed=3 + s))
        pick = jax.tree.map(lambda x: x[s:s + 1], (both.learner, both.replay, both.ep_return))
        assert_trees_equal(pick, (single.learner, single.replay, single.ep_return),
                           exact=False, atol=1e-5)


DEVICE_SCRIPT = """
import sys, jax, numpy as np
sys.path.insert(0, {root!r})
from tests.training.test_train import device_run
n_devices, leaves = device_run()
np.savez({out!r}, n_devices=n_devices, *leaves)
"""


def device_run():
    """Trains through ``train.train`` on all local devices: 4 envs (split on
    the env axis) and 2 seeds of 1 env (split on the seed axis)."""
    leaves = []
    for config in (tiny_config(total_steps=300, num_envs=4, eval_every=0),
                   tiny_config(total_steps=150, num_envs=1, seeds=2, eval_every=0)):
        _, params, _ = train.train("pendulum", config, progress=False)
        leaves += [np.asarray(x) for x in jax.tree.leaves(params)]
    return len(jax.devices()), leaves


def test_mesh_axis_follows_what_divides():
    devices = [jax.devices()[0]] * 2  # only the layout is inspected
    assert train.make_mesh(tiny_config(num_envs=4), devices).axis_names == ("env",)
    assert train.make_mesh(tiny_config(num_envs=1, seeds=2), devices).axis_names == ("seed",)
    assert train.make_mesh(tiny_config(num_envs=1, seeds=3), devices).devices.size == 1


def test_two_host_devices_match_one_device(tmp_path):
    n1, one = device_run()  # this process: one CPU device
    out = tmp_path / "params2.npz"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    proc = subprocess.run([sys.executable, "-c", DEVICE_SCRIPT.format(root=str(ROOT), out=str(out))],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    two = np.load(out)
    assert n1 == 1 and int(two["n_devices"]) == 2
    assert len(one) == len([k for k in two.files if k.startswith("arr_")]) > 0
    for i, x in enumerate(one):
        np.testing.assert_allclose(x, two[f"arr_{i}"], rtol=1e-3, atol=1e-4)
