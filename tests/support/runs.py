"""Running the trainer the way the tests do: the tiny pendulum run (its flags
and its config), the command line in a subprocess or in this process, and a
run directory read back (its log rows, its latest state)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from dadac_jax.config import serialization
from dadac_jax.runfiles import checkpoint
from dadac_jax.training import trainer as train

ROOT = Path(__file__).resolve().parents[2]

#: The tiny pendulum run: 2 envs, 32x32 nets, batch 16, chunks of 50 steps,
#: an evaluation every 200 steps, a checkpoint every 100. The replay is
#: pinned at 200 transitions (100 per env) for every budget of 200 steps or
#: more (a run holds ``min(replay_size, total_steps) / num_envs`` per env), so
#: runs of any such length have one state shape and run one compiled chunk
#: program: after the first start, a hit of the persistent compile cache.
TINY_FLAGS = ["--env", "pendulum", "--delay", "gamma", "--preset", "fast", "--hidden", "32,32",
              "--batch-size", "16", "--num-envs", "2", "--warmup", "100", "--chunk-steps", "50",
              "--replay-size", "200", "--eval-every", "200", "--eval-episodes", "2",
              "--checkpoint-every", "100", "--no-progress"]


def flags_config(*args) -> train.TrainConfig:
    """The config the command line ``args`` give (parsed, nothing run)."""
    from experiments import run

    parser = run.build_parser()
    return run.config_from_args(parser.parse_args([*map(str, args)]), parser)


def tiny_config(**changes) -> train.TrainConfig:
    """The config of ``TINY_FLAGS --steps 400``, with ``changes`` (``algo``:
    the learner's)."""
    config = flags_config(*TINY_FLAGS, "--steps", 400)
    if "algo" in changes:
        config = dataclasses.replace(config, learner=dataclasses.replace(
            config.learner, algo=changes.pop("algo")))
    return dataclasses.replace(config, **changes)


def xla_flags(*flags) -> dict:
    """The environment change (for :func:`start`'s ``env``) that gives a
    process this one's ``XLA_FLAGS`` and ``flags``."""
    return {"XLA_FLAGS": " ".join([os.environ.get("XLA_FLAGS", ""), *flags]).strip()}


def start(*argv, env=None) -> subprocess.Popen:
    """``python ARGV`` in the repository root, started (``env``: added to this
    process's environment); its output is read by :func:`finish`."""
    return subprocess.Popen([sys.executable, *map(str, argv)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, **(env or {})))


def finish(proc: subprocess.Popen, check=True, timeout=600) -> subprocess.CompletedProcess:
    """Waits for a started process; raises on a non-zero exit when ``check``.
    Processes started together run at once: their starts and compiles overlap."""
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(proc.args[1:])}: exit {proc.returncode}\n"
                             f"stdout:\n{out}\nstderr:\n{err[-4000:]}")
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def start_cli(*args, env=None) -> subprocess.Popen:
    """``python -m experiments.run ARGS``, started and left running."""
    return start("-m", "experiments.run", *args, env=env)


def run_cli(*args, env=None, check=True) -> subprocess.CompletedProcess:
    """``python -m experiments.run ARGS`` in a fresh process, to its end."""
    return finish(start_cli(*args, env=env), check=check)


def main(*args) -> int:
    """``experiments.run.main`` in this process: its return code, or the parser's exit code."""
    from experiments import run
    try:
        return run.main([*map(str, args)])
    except SystemExit as e:
        return e.code


def cli_refusal(main, argv, capsys) -> str:
    """Runs a command line's ``main(argv)`` in-process, checks it exits 2
    (argparse's error exit), and returns what it printed on stderr."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    return capsys.readouterr().err


def train_rows(out: Path) -> list[dict]:
    """The rows of a run's ``metrics.jsonl`` without their timings."""
    rows = [json.loads(line) for line in open(out / "metrics.jsonl")]
    drop = {"steps_per_s", "updates_per_s", "seconds"}
    return [{k: v for k, v in r.items() if k not in drop} for r in rows]


def train_row_count(out: Path) -> int:
    """The chunks a run has logged so far (0 before its log exists)."""
    try:
        return sum('"kind": "train"' in line for line in open(out / "metrics.jsonl"))
    except OSError:
        return 0


def wait_for_rows(out: Path, n: int, proc: subprocess.Popen, timeout: float = 300) -> None:
    """Until the run in ``out`` has logged ``n`` chunks (fails if it ends first)."""
    t0 = time.time()
    while train_row_count(out) < n:
        if proc.poll() is not None:
            raise AssertionError(f"run ended (exit {proc.returncode}) before {n} chunks:\n"
                                 f"{proc.stderr.read()[-3000:]}")
        assert time.time() - t0 < timeout, "run made no progress"
        time.sleep(0.005)


def load_state(out: Path, config: train.TrainConfig):
    """``(step, state)`` of the latest checkpoint of the run in ``out``."""
    init, _ = train.make_train(config)
    like = jax.eval_shape(init)
    step = checkpoint.latest(out / "checkpoints")
    return step, checkpoint.restore(out / "checkpoints", step, like)


def final_state(out: Path):
    """``(step, state)`` of the latest checkpoint, under the run's own config.json."""
    config = serialization.config_from_dict(json.load(open(out / "config.json")))
    return load_state(out, config)


def copy_run(run: Path, tmp_path: Path) -> Path:
    """A copy of the run directory ``run`` at ``tmp_path / "run"`` (to damage or extend)."""
    out = tmp_path / "run"
    shutil.copytree(run, out)
    return out


def assert_trees_equal(a, b, exact=True, atol=0.0):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        if exact:
            np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=atol)
