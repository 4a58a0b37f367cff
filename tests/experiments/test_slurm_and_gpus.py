"""The Slurm script and the GPU checks, run the way a user meets them.

``experiments/slurm.sbatch`` is run by bash with a stand-in ``srun`` on the
PATH that records its arguments; ``experiments.launch`` as a subprocess with a
GPU made visible (``CUDA_VISIBLE_DEVICES``) on a machine whose JAX has none.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def sbatch(tmp_path, *args, **env):
    """Runs the script; returns (exit code, srun's argv or None, stderr)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    record = tmp_path / "srun_args"
    (bin_dir / "srun").write_text(f'#!/bin/bash\nprintf "%s\\n" "$@" > {record}\n')
    (bin_dir / "srun").chmod(0o755)
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "CUDA_"))}
    environ = {**clean, "PATH": f"{bin_dir}:{os.environ['PATH']}", "VENV": sys.prefix,
               "SLURM_SUBMIT_DIR": str(ROOT), **env}
    proc = subprocess.run(["bash", str(ROOT / "experiments" / "slurm.sbatch"), *args], env=environ,
                          capture_output=True, text=True, timeout=300)
    argv = record.read_text().splitlines() if record.exists() else None
    return proc.returncode, argv, proc.stderr


def test_sbatch_flags_add_to_its_defaults(tmp_path):
    code, argv, err = sbatch(tmp_path, "--env", "ant", "--steps", "1000")
    assert code == 0, err
    assert argv[:4] == ["--kill-on-bad-exit=1", "python", "-m", "experiments.run"]
    run = argv[4:]
    assert run[:7] == ["--env", "humanoid", "--delay", "double_gaussian", "--seeds", "8", "--layout"]
    assert run[8:12] == ["--env", "ant", "--steps", "1000"]  # after the defaults: they win
    assert run[-2:] == ["--distributed", "--no-progress"]


def test_sbatch_resume_adds_no_defaults(tmp_path):
    code, argv, err = sbatch(tmp_path, "--resume", "runs/x")
    assert code == 0, err
    assert argv[4:] == ["--resume", "runs/x", "--distributed", "--no-progress"]


def test_sbatch_with_gpus_that_jax_cannot_see_stops_before_srun(tmp_path):
    code, argv, err = sbatch(tmp_path, "--env", "ant", SLURM_JOB_GPUS="0",
                             CUDA_VISIBLE_DEVICES="0")
    assert code == 2 and argv is None
    assert "GPUs 0 were asked for, but JAX sees none" in err and '.[cuda]' in err


def launch(*args, **env):
    environ = {**os.environ, **env}
    return subprocess.run([sys.executable, "-m", "experiments.launch", *args], cwd=ROOT,
                          env=environ, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("visible", ["0", "0,1"])
def test_launch_refuses_gpus_that_jax_cannot_see(visible):
    proc = launch("--processes", "1", "--module", "tests.launch_child", "--", "fail=0:0",
                  CUDA_VISIBLE_DEVICES=visible)
    assert proc.returncode == 2, proc.stderr
    assert f"GPUs {visible} were asked for, but JAX sees none (its backend here is cpu)" in proc.stderr
    assert "processes (pids" not in proc.stderr  # nothing was started


def test_launch_check_gpus_and_cpu():
    assert launch("--check-gpus", CUDA_VISIBLE_DEVICES="0").returncode == 2
    none = launch("--check-gpus", CUDA_VISIBLE_DEVICES="")
    assert none.returncode == 2 and "no GPU is visible" in none.stderr
    cpu = launch("--cpu", "--processes", "1", "--module", "tests.launch_child", "--", "fail=0:0",
                 CUDA_VISIBLE_DEVICES="0")
    assert cpu.returncode == 0, cpu.stderr


def test_the_backend_line_names_the_platform_and_devices():
    import jax

    from experiments.run import backend_line

    assert backend_line() == f"cpu, {jax.device_count()} device{'s' * (jax.device_count() > 1)}"
