"""The end-to-end trainer: the run directory, determinism, resume equality,
seeds, memory, CLI."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from dadac_jax.runfiles import checkpoint
from dadac_jax.config import serialization
from dadac_jax.training import trainer as train
from tests.support.runs import (TINY_FLAGS, assert_trees_equal, cli_refusal, copy_run, load_state,
                                main, run_cli, tiny_config, train_rows)

pytestmark = pytest.mark.xdist_group("tiny_run")  # one xdist worker computes the shared tiny run


@pytest.mark.slow
def test_cli_end_to_end_writes_run_directory(tiny_run):
    out, proc = tiny_run
    for name in ("config.json", "train.csv", "eval.csv", "metrics.jsonl", "curve.png", "summary.md"):
        assert (out / name).is_file(), name
    assert any((out / "tb").iterdir())
    assert checkpoint.latest(out / "checkpoints") == 400
    evals = [r for r in train_rows(out) if r["kind"] == "eval"]
    assert [r["step"] for r in evals] == [0, 200, 400]  # 0: the untrained policy
    assert "| dadac | pendulum | gamma |" in proc.stdout
    config = json.load(open(out / "config.json"))
    assert config["num_envs"] == 2 and config["learner"]["hidden_sizes"] == [32, 32]


@pytest.mark.slow
def test_resume_in_fresh_process_is_bitwise_equal(tiny_run, tmp_path):
    straight, split = tiny_run[0], tmp_path / "split"
    config = serialization.config_from_dict(json.load(open(straight / "config.json")))
    # A replay smaller than half the run: both runs size it alike and the ring wraps.
    assert config.replay_per_env * config.num_envs <= 200 < 400
    run_cli(*TINY_FLAGS, "--steps", "200", "--out", str(split))
    assert checkpoint.latest(split / "checkpoints") == 200
    run_cli("--resume", str(split), "--steps", "400", "--no-progress")
    s1, a = load_state(straight, config)
    s2, b = load_state(split, config)
    assert s1 == s2 == 400
    assert int(a.updates) > 0
    assert_trees_equal(a, b, exact=True)
    rows_a, rows_b = train_rows(straight), train_rows(split)
    assert rows_a == rows_b


@pytest.mark.slow
def test_resume_refuses_other_config(tiny_run, tmp_path, capsys):
    out = copy_run(tiny_run[0], tmp_path)
    assert main("--resume", out, "--algo", "sac", "--no-progress") == 2
    err = capsys.readouterr().err
    assert "learner.algo" in err and "'dadac'" in err and "'sac'" in err
    assert main("--resume", tmp_path / "nowhere") == 2
    assert "config.json" in capsys.readouterr().err


@pytest.mark.parametrize("args, message", [
    (["--env", "nosuchenv"], "nosuchenv"),
    (["--algo", "ppo"], "ppo"),
    (["--delay", "gauss"], "gauss"),
    (["--obs-delay", "fixed:-1"], "fixed:-1"),
    (["--delay", "markov:fixed:1/fixed:3@0.9,0.2/0.5,0.5"], "not stochastic: row 0 sums to 1.1"),
    (["--action-delay", "markov:fixed:1/pmf:0.5,0.6@0.5,0.5/0.5,0.5"],
     "bad delay spec 'pmf:0.5,0.6': delay PMF must sum to 1, sums to 1.1"),
    (["--delay", "markov:fixed:1/fixed:3@1,0/0,1"], "more than one stationary distribution"),
    (["--obs-loss", "1"], "obs_loss must be in [0, 1), got 1.0"),
    (["--sensor-delay", "a=0:2=fixed:1", "--sensor-delay", "b=1:3=fixed:2"],
     "sensor groups 'a' (0:2) and 'b' (1:3) overlap"),
    (["--sensor-delay", "a=0:2=pmf:0.5,0.6"], "sensor group 'a': bad delay spec 'pmf:0.5,0.6'"),
    (["--sensor-delay", "a=0:1=fixed:1", "--obs-loss", "0.1"],
     "--sensor-delay a=0:1=fixed:1 does not combine with --obs-loss 0.1"),
    (["--algo", "dcac", "--delay", "fixed:1", "--sensor-delay", "a=0:1=fixed:1"],
     "--sensor-delay a=0:1=fixed:1 does not apply to dcac"),
    (["--action-loss", "-0.5"], "action_loss must be in [0, 1), got -0.5"),
    (["--algo", "dcac", "--delay", "uniform:1:2", "--obs-loss", "0.1"],
     "--obs-loss 0.1 does not apply to dcac: with packet loss the held observation can be older"),
    (["--delay", "bursty_link", "--obs-delay-switch", "1000:gamma"],
     "--obs-delay-switch switches between independent delays; 'bursty_link' is a Markov channel"),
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
    (["--vectorization", "threads"], "threads"),
    (["--vectorization", "async"], "--vectorization async applies to Gymnasium envs (gym:<id>), "
                                   "which step on the host; env 'pendulum' steps inside"),
])
def test_cli_bad_values_exit_2_with_message(args, message, capsys):
    from experiments import run
    assert message in cli_refusal(run.main, ["--env", "pendulum", *args, "--no-progress"], capsys)


@pytest.mark.slow
@pytest.mark.parametrize("env", ["pendulum", "gym:Pendulum-v1"])
def test_a_lossy_link_in_milliseconds_trains_from_the_command_line_on_both_env_paths(env,
                                                                                    tmp_path):
    """Packet loss on both streams and an observation delay in milliseconds
    through the trainer: the run trains and evaluates, its config keeps the
    losses and the delay whole (with its period), and the loaded policy's env
    loses packets and delays them as the run's did."""
    import dadac_jax
    from dadac_jax.core import delays

    out = tmp_path / "run"
    flags = [f if f != "pendulum" else env for f in TINY_FLAGS]
    assert main(*flags, "--obs-loss", "0.2", "--action-loss", "0.1", "--steps", 200,
                "--delay", "ms:uniform:10:50", "--control-period-ms", "20", "--out", out) == 0
    rows = train_rows(out)
    assert [r["step"] for r in rows if r["kind"] == "eval"] == [0, 200]
    assert np.isfinite([r["critic_loss"] for r in rows if r.get("critic_loss")]).all()
    saved = json.loads((out / "config.json").read_text())
    assert (saved["obs_loss"], saved["action_loss"]) == (0.2, 0.1)
    assert saved["obs_delay"]["name"] == "ms:uniform:10:50@20"
    made = dadac_jax.load_policy(out).make_env()
    assert (made.obs_loss, made.action_loss) == (0.2, 0.1)
    pmf = made.obs_delay_pmf if env.startswith("gym:") else made.obs_delay.pmf
    np.testing.assert_allclose(pmf, delays.get("ms:uniform:10:50@20").pmf, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("env", ["pendulum", "gym:Pendulum-v1"])
def test_sensor_groups_and_a_markov_channel_train_from_the_command_line_on_both_env_paths(
        env, tmp_path):
    """A sensor group with its delay in milliseconds, and a Markov action
    channel, through the trainer: the run trains, its config keeps the group
    whole (with the period) and the channel, and the loaded policy's env
    delays the group and the actions as the run's did."""
    import dadac_jax
    from dadac_jax.core import delays

    out = tmp_path / "run"
    flags = [f if f != "pendulum" else env for f in TINY_FLAGS]
    assert main(*flags, "--steps", 200, "--sensor-delay", "speed=2:3=ms:uniform:30:90",
                "--control-period-ms", "20", "--action-delay", "bursty_link", "--out", out) == 0
    rows = train_rows(out)
    assert [r["step"] for r in rows if r["kind"] == "eval"] == [0, 200]
    assert np.isfinite([r["critic_loss"] for r in rows if r.get("critic_loss")]).all()
    saved = json.loads((out / "config.json").read_text())
    assert saved["sensor_delays"] == ["speed=2:3=ms:uniform:30:90@20"]
    assert saved["action_delay"]["name"] == "bursty_link"
    made = dadac_jax.load_policy(out).make_env()
    if env.startswith("gym:"):
        assert made.action_link is not None  # a Markov channel, its link state running
        obs, info = made.reset(seed=0)
        ages = [made.step(np.zeros(1, np.float32))[4]["sensor_ages"][0] for _ in range(30)]
    else:
        assert made.action_delay == delays.get("bursty_link")
        state = made.reset(jax.random.PRNGKey(0))
        ages = []
        for _ in range(30):
            state = made.step(state, np.zeros(1, np.float32))
            ages.append(int(state.info["sensor_ages"][0]))
    assert set(ages[5:]) <= {2, 3, 4, 5} and len(set(ages[5:])) > 1, ages  # 30..90 ms at 20: 2..5


@pytest.mark.parametrize("env", ["pendulum", "gym:Pendulum-v1"])
def test_a_sensor_group_out_of_range_exits_2_naming_it_on_both_env_paths(env, tmp_path, capsys):
    assert main("--env", env, "--sensor-delay", "tail=2:4=fixed:1", "--no-progress",
                "--out", tmp_path / "run") == 2
    assert (f"env {env!r}: sensor group 'tail' (2:4) is out of range: the observation has 3 "
            "components (0:3)") in capsys.readouterr().err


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
    def estimate(**changes):  # a replay of 200 per env: room for a 151-step window
        config = tiny_config(replay_size=400, **changes)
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
    """Runs ``chunks`` chunks of ``config``'s chunk program, compiled as a run
    compiles it (``train.compile_programs``: the persistent cache holds it once
    a run of the same shapes has started); configs that differ only in seed
    share it, each seed from its own initial state."""
    key = dataclasses.replace(config, seed=0)
    if key not in _COMPILED:
        init, _ = train.make_train(key)
        _COMPILED[key] = (jax.jit(init), train.compile_programs(key).run_chunk)
    init, run = _COMPILED[key]
    keys = jax.numpy.stack([jax.random.PRNGKey(config.seed + s) for s in range(config.seeds)])
    state = init(keys)
    out = []
    for _ in range(chunks):
        state, m = run(state)
        out.append(jax.device_get(m))
    return state, out


@pytest.mark.slow
def test_same_seed_gives_identical_metrics():
    config = tiny_config()
    s1, m1 = _run_chunks(config)
    s2, m2 = _run_chunks(config)
    assert int(s1.updates) > 0
    assert_trees_equal(m1, m2, exact=True)
    assert_trees_equal(s1.learner, s2.learner, exact=True)
    _, m3 = _run_chunks(tiny_config(seed=5))
    assert not np.allclose(m1[-1].learner["critic_loss"], m3[-1].learner["critic_loss"])


@pytest.mark.slow
def test_two_seeds_equal_two_single_seed_runs():
    both, _ = _run_chunks(tiny_config(seeds=2, seed=3))
    for s in (0, 1):
        single, _ = _run_chunks(tiny_config(seeds=1, seed=3 + s))
        pick = jax.tree.map(lambda x: x[s:s + 1], (both.learner, both.replay, both.ep_return))
        assert_trees_equal(pick, (single.learner, single.replay, single.ep_return),
                           exact=False, atol=1e-5)


def test_mesh_axis_follows_what_divides():
    devices = [jax.devices()[0]] * 2  # only the layout is inspected
    assert train.make_mesh(tiny_config(num_envs=4), devices).axis_names == ("env",)
    assert train.make_mesh(tiny_config(num_envs=1, seeds=2), devices).axis_names == ("seed",)
    assert train.make_mesh(tiny_config(num_envs=1, seeds=3), devices).devices.size == 1
