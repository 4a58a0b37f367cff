"""Training over several devices and processes (JAX's multi-process runtime),
the way a user starts it: ``experiments.launch`` in a subprocess, two
processes of one CPU device each, gloo between them; and one process of two
host devices.

Two processes of one device run the same global program as one process of
two host devices, so their logs and states are bitwise equal, for both
layouts; one process of two host devices trains what one device trains (to
float tolerance). A killed process stops the launch within a bound; the run
resumes from its last complete checkpoint, and an interrupt to one process
stops every process with one checkpoint; the twice-resumed launch is the one
compared with one process of two devices, uninterrupted. A resume by another
process count is refused.
"""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from dadac_jax.runfiles import checkpoint
from tests.support.runs import (ROOT, TINY_FLAGS, assert_trees_equal, cli_refusal, final_state,
                                finish, start, start_cli, tiny_config, train_rows, xla_flags)

pytestmark = pytest.mark.xdist_group("tiny_run")  # one xdist worker computes the shared tiny run

STEPS = 400
TWO_DEVICES = xla_flags("--xla_force_host_platform_device_count=2")


def launch_argv(*args, launcher=()) -> list[str]:
    return ["-m", "experiments.launch", "--processes", "2", *launcher, "--", *map(str, args)]


def launch_command(*args, launcher=()) -> list[str]:
    return [sys.executable, *launch_argv(*args, launcher=launcher)]


def start_launch_run(*args) -> subprocess.Popen:
    """``experiments.launch`` of 2 processes running ``experiments.run ARGS``, started."""
    return start(*launch_argv(*args))


def launch(*args, check=True) -> subprocess.CompletedProcess:
    return finish(start_launch_run(*args), check=check)


def start_launch(*args) -> tuple[subprocess.Popen, list[int]]:
    """The launcher, started, and the pids of its processes (from its first line)."""
    proc = subprocess.Popen(launch_command(*args), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    first = proc.stderr.readline()
    m = re.match(r"launch: 2 processes \(pids (\d+), (\d+)\)", first)
    assert m, first
    return proc, [int(m.group(1)), int(m.group(2))]


def wait_for_step(out: Path, step: int, proc: subprocess.Popen, timeout: float = 300) -> None:
    """Until the run in ``out`` has logged a train row at ``step`` or later."""
    t0 = time.time()
    while not any(r["kind"] == "train" and r["step"] >= step for r in _rows(out)):
        assert proc.poll() is None, f"launch ended (exit {proc.returncode}) before step {step}"
        assert time.time() - t0 < timeout, "the run made no progress"
        time.sleep(0.05)


def wait_for_checkpoint(out: Path, after: int, proc: subprocess.Popen, timeout: float = 300):
    """Until the run in ``out`` has a checkpoint of a step after ``after``."""
    t0 = time.time()
    while checkpoint.latest(out / "checkpoints") <= after:
        assert proc.poll() is None, f"launch ended (exit {proc.returncode}) before a checkpoint"
        assert time.time() - t0 < timeout, "the run made no progress"
        time.sleep(0.05)


def _rows(out: Path) -> list[dict]:
    try:
        return [json.loads(line) for line in open(out / "metrics.jsonl") if line.strip()]
    except (OSError, ValueError):
        return []


# 2 envs: one per device (the env layout); a checkpoint every 2 chunks. The
# one-device run of these flags is the session's ``tiny_run``.
ENV_FLAGS = [*TINY_FLAGS, "--steps", str(STEPS)]
SEED_FLAGS = [*TINY_FLAGS, "--steps", "300", "--num-envs", "1", "--seeds", "2", "--layout", "seed"]


def backend(proc) -> str:
    """The devices a finished run says it ran on (its ``backend:`` line)."""
    return re.search(r"^backend: (.*)$", proc.stderr, re.M).group(1)


def interrupted_launch(out: Path) -> dict:
    """The env layout trained as 2 processes through every way a launch ends
    early, each resumed: process 1 killed (SIGKILL) past the checkpoint at
    100, the launch resumed and process 1 interrupted (SIGINT) past the next
    checkpoint, resumed again to the end. What each part said and left
    behind, for the tests to check."""
    import contextlib
    import io

    from experiments import run

    seen = {}
    proc, pids = start_launch(*ENV_FLAGS, "--out", out)
    wait_for_step(out, 150, proc)  # past the checkpoint at 100
    # the run directory is held while the run lives: another process's run on it is refused
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        seen["second_writer"] = (run.main(["--resume", str(out), "--no-progress"]), err.getvalue(),
                                 pids[0])
    os.kill(pids[1], signal.SIGKILL)
    t0 = time.time()
    _, err = proc.communicate(timeout=120)
    seen["killed"] = dict(pids=pids, returncode=proc.returncode, waited=time.time() - t0, err=err,
                          kept=checkpoint.list_steps(out / "checkpoints"))

    # resumed as 2 processes; a SIGINT to process 1 alone stops both after the same chunk
    proc, pids = start_launch("--resume", out, "--no-progress")
    wait_for_checkpoint(out, seen["killed"]["kept"][-1], proc)  # (the old log has rows past it)
    os.kill(pids[1], signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    seen["interrupted"] = dict(pids=pids, returncode=proc.returncode, err=err,
                               saved=checkpoint.list_steps(out / "checkpoints")[-1])
    seen["resumed"] = launch("--resume", out, "--no-progress")
    return seen


@pytest.fixture(scope="module")
def env_runs(tmp_path_factory, tiny_run) -> dict:
    """The env layout: 2 processes x 1 device (interrupted twice and resumed,
    :func:`interrupted_launch`), 1 process x 2 host devices, and 1 process x 1
    device (``tiny_run``), uninterrupted; each one's ``backend:`` line. One
    launch serves the tests of the layout and of its interruptions: a resumed
    run equals an uninterrupted one (``test_faults``, ``test_train``), so the
    resumed launch stands for the uninterrupted one beside one process."""
    root = tmp_path_factory.mktemp("distributed")
    one = start_cli(*ENV_FLAGS, "--out", root / "one_process", env=TWO_DEVICES)  # meanwhile
    seen = interrupted_launch(root / "two_processes")
    one = finish(one)
    return {"two_processes": root / "two_processes", "one_process": root / "one_process",
            "one_device": tiny_run[0], "interruptions": seen,
            "backend": {"two_processes": backend(seen["resumed"]), "one_process": backend(one),
                        "one_device": backend(tiny_run[1])}}


@pytest.fixture(scope="module")
def seed_runs(tmp_path_factory) -> dict:
    """The seed layout, uninterrupted, as :func:`env_runs` (its own one-device run)."""
    import contextlib
    import io

    from experiments import run

    root = tmp_path_factory.mktemp("seed_layout")
    started = (start_launch_run(*SEED_FLAGS, "--out", root / "two_processes"),
               start_cli(*SEED_FLAGS, "--out", root / "one_process", env=TWO_DEVICES))
    # meanwhile the one-device run: the command line's main in this process (one device)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert run.main([*SEED_FLAGS, "--out", str(root / "one_device")]) == 0, err.getvalue()
    single = subprocess.CompletedProcess([], 0, "", err.getvalue())
    two, one = map(finish, started)  # all three at once
    return {"two_processes": root / "two_processes", "one_process": root / "one_process",
            "one_device": root / "one_device",
            "backend": {"two_processes": backend(two), "one_process": backend(one),
                        "one_device": backend(single)}}


def assert_same_run(a: Path, b: Path) -> None:
    rows_a, rows_b = train_rows(a), train_rows(b)
    assert any(r["kind"] == "train" and r.get("critic_loss") is not None for r in rows_a)
    assert rows_a == rows_b
    (step_a, state_a), (step_b, state_b) = final_state(a), final_state(b)
    assert step_a == step_b and int(state_a.updates) > 0
    assert_trees_equal(state_a, state_b, exact=True)


@pytest.mark.slow
def test_env_layout_two_processes_equal_one_process_of_two_devices(env_runs):
    two = env_runs["two_processes"]
    assert_same_run(two, env_runs["one_process"])
    record = json.loads((two / "checkpoints" / f"step_{STEPS}.json").read_text())
    assert record["processes"] == 2
    # every process's shards are in the checkpoint, and its record checks them all
    assert {"ocdbt.process_0", "ocdbt.process_1"} <= {p.name for p in (two / "checkpoints" /
                                                                        f"step_{STEPS}").iterdir()}
    assert any(name.startswith("ocdbt.process_1/") for name in record["files"])
    # process 0 alone wrote the logs: each row once
    steps = [r["step"] for r in _rows(two) if r["kind"] == "train"]
    assert steps == sorted(set(steps)) and steps[-1] == STEPS
    for name in ("config.json", "train.csv", "eval.csv", "curve.png", "summary.md"):
        assert (two / name).is_file(), name


@pytest.mark.slow
def test_seed_layout_two_processes_equal_one_process_of_two_devices(seed_runs):
    assert_same_run(seed_runs["two_processes"], seed_runs["one_process"])
    evals = [r for r in train_rows(seed_runs["two_processes"]) if r["kind"] == "eval"]
    assert len(evals[-1]["returns"]) == 2  # both seeds' returns, each held by one process


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["env", "seed"])
def test_two_host_devices_match_one_device(layout, env_runs, seed_runs):
    """One process of 2 host devices (the env layout: 1 env per device; the
    seed layout: 1 seed per device) trains the parameters 1 device trains."""
    runs = {"env": env_runs, "seed": seed_runs}[layout]
    assert runs["backend"] == {"two_processes": "cpu, 2 devices over 2 processes",
                               "one_process": "cpu, 2 devices", "one_device": "cpu, 1 device"}
    (s1, one), (s2, two) = final_state(runs["one_device"]), final_state(runs["one_process"])
    assert s1 == s2 and int(one.updates) > 0
    a, b = jax.tree.leaves(one.learner.params), jax.tree.leaves(two.learner.params)
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-3, atol=1e-4)


@pytest.mark.slow
def test_a_killed_process_ends_the_launch_and_an_interrupt_stops_every_process(env_runs):
    seen = env_runs["interruptions"]
    code, err, holder = seen["second_writer"]
    assert code == 2 and f"in use by process {holder}" in err
    killed = seen["killed"]
    assert killed["returncode"] != 0 and killed["waited"] < 60, (
        killed["returncode"], killed["waited"], killed["err"][-3000:])
    assert f"process 1 (pid {killed['pids'][1]}) was killed by SIGKILL" in killed["err"]
    kept = killed["kept"]
    assert kept and kept[-1] < STEPS
    # one checkpoint at the chunk both stopped after: process 0's record over both's shards
    stopped = seen["interrupted"]
    assert stopped["returncode"] == 130, stopped["err"][-3000:]
    for i in (1, 0):
        assert f"process {i} (pid {stopped['pids'][i]}) was interrupted (exit 130" in stopped["err"]
    saved = stopped["saved"]
    assert kept[-1] < saved < STEPS and f"checkpoint saved at step {saved}" in stopped["err"]
    # and the run resumed from it to the end equals one process of two devices
    # (test_env_layout_two_processes_equal_one_process_of_two_devices)


@pytest.mark.slow
def test_a_resume_by_another_process_count_is_refused(env_runs, tmp_path, capsys):
    from experiments import run

    assert run.main(["--resume", str(env_runs["two_processes"]), "--steps", "600",
                     "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "written by 2 processes and this run has 1" in err
    assert "resume it as 2 processes" in err
    one = tmp_path / "one"
    shutil.copytree(env_runs["one_process"], one)
    proc = launch("--resume", one, "--steps", "600", "--no-progress", check=False)
    assert proc.returncode == 2
    assert "written by 1 process and this run has 2" in proc.stderr
    assert proc.stderr.count("written by 1 process") == 1  # said once, by process 0
    for i in (0, 1):  # and every process refused it, at once
        assert re.search(rf"launch: process {i} \(pid \d+\) exited with code 2", proc.stderr)
    assert checkpoint.list_steps(one / "checkpoints")[-1] == STEPS  # nothing changed


def run_launcher(*child_args, grace=30.0, after=None) -> subprocess.CompletedProcess:
    """The launcher over ``tests/launch_child.py`` (no JAX); ``after(proc)`` runs
    once both stand-ins are ready."""
    proc = subprocess.Popen(launch_command(*child_args, launcher=(
        "--module", "tests.launch_child", "--grace", str(grace))), cwd=ROOT,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if after is not None:
        ready = [proc.stdout.readline() for _ in range(2)]
        assert sorted(ready) == ["process 0 ready\n", "process 1 ready\n"], ready
        after(proc)
    out, err = proc.communicate(timeout=60)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def test_the_launcher_forwards_a_signal_once_to_every_process():
    done = run_launcher(after=lambda proc: proc.send_signal(signal.SIGTERM))
    assert done.returncode == 143
    for i in (0, 1):
        assert done.stdout.count(f"process {i} got SIGTERM") == 1, done.stdout


def test_the_launcher_returns_the_first_failure_and_ends_the_others():
    t0 = time.time()
    done = run_launcher("fail=1:7", grace=1)
    assert done.returncode == 7 and time.time() - t0 < 30
    assert re.search(r"launch: process 1 \(pid \d+\) exited with code 7; the other processes stop",
                     done.stderr), done.stderr
    assert re.search(r"launch: process 0 \(pid \d+\) still running 1 s after process 1 stopped; "
                     "killing it", done.stderr), done.stderr


def test_the_launcher_refuses_what_it_sets_itself(capsys):
    from experiments import launch

    with pytest.raises(SystemExit) as e:
        launch.main(["--processes", "2", "--", "--env", "pendulum", "--process-id", "1"])
    assert e.value.code == 2
    assert "--process-id: the launcher sets these" in capsys.readouterr().err


@pytest.mark.parametrize("argv, says", [
    (["--distributed", "--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"],
     "coordinator 'nohost' is not HOST:PORT"),
    (["--distributed", "--coordinator", "127.0.0.1:70000", "--num-processes", "2",
      "--process-id", "0"], "coordinator '127.0.0.1:70000' is not HOST:PORT"),
    (["--distributed", "--coordinator", "127.0.0.1:1234", "--num-processes", "2",
      "--process-id", "2"], "process_id must be in 0..1 (num_processes 2), got 2"),
    (["--distributed", "--coordinator", "127.0.0.1:1234", "--process-id", "0"],
     "missing num_processes"),
    (["--coordinator", "127.0.0.1:1234"], "--coordinator apply to --distributed runs only"),
    (["--distributed", "--heartbeat-timeout", "0"], "heartbeat_timeout must be an integer >= 1"),
])
def test_bad_distributed_options_are_refused_by_name(argv, says, capsys):
    from experiments import run

    assert says in cli_refusal(run.main, ["--env", "pendulum", *argv], capsys)


def test_a_layout_that_does_not_divide_is_refused_with_the_figures():
    from dadac_jax.training import layout
    from dadac_jax.core.errors import ConfigError

    two = [jax.devices()[0]] * 2  # only the layout is inspected
    with pytest.raises(ConfigError, match=r"layout='env' splits num_envs over 2 devices: "
                                          r"num_envs=3 is not a multiple of 2"):
        layout.make_mesh(tiny_config(num_envs=3, layout="env"), two)
    with pytest.raises(ConfigError, match=r"seeds=1 is not a multiple of 2"):
        layout.make_mesh(tiny_config(layout="seed"), two)
    assert layout.make_mesh(tiny_config(num_envs=1, seeds=2, layout="seed"), two).axis_names == \
        ("seed",)
    # auto on one process: the largest device count that divides (here 1)
    assert layout.make_mesh(tiny_config(num_envs=3), two).devices.size == 1
