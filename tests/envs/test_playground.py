"""MuJoCo Playground's DM Control Suite through the registry and the delay
transform (``playground:<Task>``): names, sizes, refusals, delayed steps and
a tiny training run.

The tests that build a task need the ``playground`` extra (the test extra
installs it); the name and refusal tests run without it.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

import dadac_envs as envs
from dadac_envs import playground
from dadac_jax.runfiles import checkpoint
from tests.support.runs import TINY_FLAGS, cli_refusal, flags_config, main, run_cli, train_rows

#: Importing ``mujoco_playground`` takes seconds: one xdist worker runs the
#: file's tests, so one process pays it (the training run's subprocess aside).
pytestmark = pytest.mark.xdist_group("test_playground")

#: The suite's cheapest task to compile (a cart and a pole).
TASK = "playground:CartpoleBalance"


def test_the_suite_is_registered_and_matched_case_insensitively():
    names = envs.names()
    assert "playground:CheetahRun" in names and "playground:WalkerWalk" in names
    assert len([n for n in names if n.startswith("playground:")]) == 25
    assert envs.canonical_name(" Playground:cheetahrun ") == "playground:CheetahRun"
    info = envs.describe("playground:HopperHop")  # from the table: nothing built
    assert (info.obs_size, info.action_size, info.episode_length, info.kind) == \
        (15, 4, 1000, "playground")
    with pytest.raises(ValueError, match=r"unknown Playground task 'playground:Nope'; valid: "
                                         r"playground:AcrobotSwingup"):
        envs.canonical_name("playground:Nope")


def test_the_cli_takes_a_playground_name_and_refuses_an_unknown_one(capsys):
    from experiments import run

    config = flags_config("--env", "playground:cheetahrun", "--preset", "fast")
    assert config.env == "playground:CheetahRun"
    err = cli_refusal(run.main, ["--env", "playground:CheetaRun", "--no-progress"], capsys)
    assert "unknown Playground task 'playground:CheetaRun'" in err and "Traceback" not in err
    listing = "\n".join(run.list_lines())
    assert "playground:CheetahRun" in listing and "obs 17" in listing


def test_without_playground_a_task_is_refused_with_the_install_command(tmp_path):
    """A Python where ``mujoco_playground`` cannot be imported (a stand-in
    package that raises) refuses the run before compiling: exit 2, one line."""
    fake = tmp_path / "site" / "mujoco_playground"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('No module named mujoco_playground')\n")
    proc = run_cli(*TINY_FLAGS, "--env", TASK, "--steps", "200", "--out", tmp_path / "run",
                   env={"PYTHONPATH": str(fake.parent)}, check=False)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "needs MuJoCo Playground, which is not installed" in proc.stderr
    assert 'pip install -e ".[playground]"' in proc.stderr and "Traceback" not in proc.stderr


def test_the_download_suites_are_refused_naming_why():
    pytest.importorskip("mujoco_playground")
    with pytest.raises(ValueError, match="locomotion tasks fetch the mujoco_menagerie"):
        envs.canonical_name("playground:Go1JoystickFlatTerrain")
    with pytest.raises(ValueError, match="manipulation tasks fetch the mujoco_menagerie"):
        envs.make("playground:PandaPickCube")


#: One task of each model and observation function of the suite (the other
#: tasks of a domain differ from it in reward only).
ONE_PER_DOMAIN = ["AcrobotSwingup", "BallInCup", "CartpoleBalance", "CheetahRun", "FingerSpin",
                  "FingerTurnEasy",
                  "FishSwim", "HopperHop", "HumanoidRun", "PendulumSwingup", "PointMass",
                  "ReacherEasy", "SwimmerSwimmer6", "WalkerWalk"]


@pytest.mark.slow
def test_the_table_sizes_are_the_built_models(tmp_path, monkeypatch):
    pytest.importorskip("mujoco_playground")
    monkeypatch.chdir(tmp_path)  # MuJoCo appends cheetah.xml's deprecation warning to ./MUJOCO_LOG.TXT
    for task in ONE_PER_DOMAIN:
        name = playground.PREFIX + task
        built = envs.describe(name, build=True)
        assert (built.obs_size, built.action_size, built.episode_length) == \
            (*playground.DM_CONTROL_SIZES[task], playground.DEFAULT_EPISODE_LENGTH), name


@pytest.mark.slow
def test_a_delayed_playground_task_shifts_observations_and_resets_at_its_time_limit():
    """``fixed:2`` observation and ``fixed:1`` action delay, a 6-step time
    limit: the agent sees the true observation of 2 steps before, the
    episode ends (truncated) 2 steps after the simulator's, and the physics
    restarts from the cached initial state."""
    pytest.importorskip("mujoco_playground")
    k, T, n = 2, 14, 2
    env = envs.make(TASK, obs_delay="fixed:2", action_delay="fixed:1", episode_length=6)
    assert env.observation_size == 5 and env.action_size == 1
    s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), n))
    acts = jax.random.uniform(jax.random.PRNGKey(1), (T, n, 1), minval=-1, maxval=1)

    def body(s, a):
        s = jax.vmap(env.step)(s, a)
        return s, (s.obs, s.info["true_obs"], s.done, s.info["truncated"], s.info["obs_age"])

    _, (obs, true_obs, done, trunc, age) = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(s, acts)
    obs, true_obs = np.asarray(obs), np.asarray(true_obs)
    np.testing.assert_array_equal(obs[k:6], true_obs[:6 - k])  # before the first reset
    np.testing.assert_array_equal(np.asarray(age)[:4], np.minimum(np.arange(1, 5), k)[:, None]
                                  .repeat(n, 1))
    ends = np.nonzero(np.asarray(done)[:, 0])[0]
    assert ends[0] == 6 - 1 + k and np.asarray(trunc)[ends[0], 0] == 1.0, ends
    assert np.isfinite(obs).all()


@pytest.mark.slow
def test_a_playground_task_trains_checkpoints_and_evaluates(tmp_path, capsys):
    pytest.importorskip("mujoco_playground")
    out = tmp_path / "run"
    # episodes of 50 steps: the evaluations step MJX on the CPU, slowly. The command
    # line's main in this process, where Playground is imported already.
    code = main(*TINY_FLAGS, "--env", TASK, "--episode-length", "50", "--steps", "200",
                "--out", out)
    err = capsys.readouterr().err
    assert code == 0, err[-3000:]
    assert "backend: cpu" in err
    rows = train_rows(out)
    evals = [r for r in rows if r["kind"] == "eval"]
    assert [r["step"] for r in evals] == [0, 200] and all(np.isfinite(r["return_mean"]) for r in evals)
    assert any(r["kind"] == "train" and r.get("critic_loss") is not None for r in rows)
    assert checkpoint.verify(out / "checkpoints", 200)["step"] == 200
    assert '"env": "playground:CartpoleBalance"' in (out / "config.json").read_text()
