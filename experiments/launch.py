"""Start a multi-process training on this machine.

  python -m experiments.launch --processes 2 -- --env pendulum --delay gamma --preset fast

starts N processes of ``python -m experiments.run <arguments> --distributed``
(JAX's multi-process runtime: one training over every process's devices),
process 0 coordinating on a free local port. On CPU each process has one
device (``--devices-per-process`` more) and the processes talk through
gloo; on a machine with GPUs each process gets its own
(``CUDA_VISIBLE_DEVICES``), which is how one host's GPUs train together.

Ctrl-C (SIGINT) or SIGTERM to the launcher goes to every process: they stop
after the same chunk and save one checkpoint. When a process ends with an
error or is killed, the others stop too (JAX's coordination service notices
the lost process within ``--heartbeat-timeout`` seconds); any still running
``--grace`` seconds later are killed. If the launcher itself is killed, its
processes get SIGTERM (Linux).

Where GPUs are visible (``CUDA_VISIBLE_DEVICES``, ``nvidia-smi``) the launcher
first checks that JAX sees them and refuses to start (exit 2) when it does
not (a CPU-only JAX install): ``pip install -e ".[cuda]"`` installs CUDA JAX,
``--cpu`` trains on host CPU devices anyway. ``--check-gpus`` makes only that
check (exit 0 or 2; ``experiments/slurm.sbatch`` runs it before ``srun``).

Exit code: the first non-zero exit code of a process (a process killed by a
signal counts as 128 + the signal's number), 2 for a refusal, else 0.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time

__all__ = ["main", "free_port", "child_commands", "jax_backend", "gpu_refusal"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _visible_gpus() -> list[str]:
    """The GPUs this launcher may hand out: ``CUDA_VISIBLE_DEVICES`` when set,
    else what ``nvidia-smi -L`` lists (none without an NVIDIA driver)."""
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        return [g for g in visible.split(",") if g.strip()]
    try:
        out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return []
    return [str(i) for i, line in enumerate(out.stdout.splitlines()) if line.startswith("GPU ")]


def jax_backend() -> str:
    """The backend JAX picks in a fresh process of this Python (``gpu``, ``cpu``, ...),
    asked of a child so that this launcher holds no device."""
    code = "import jax; print(jax.default_backend())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    lines = out.stdout.strip().splitlines()
    return lines[-1] if out.returncode == 0 and lines else f"none ({out.stderr.strip()[-300:]})"


def gpu_refusal(gpus: list[str]) -> str | None:
    """Why a run asked to use the GPUs ``gpus`` cannot (JAX sees no GPU), or None."""
    backend = jax_backend()
    if backend in ("gpu", "cuda", "rocm"):
        return None
    return (f"GPUs {','.join(gpus)} were asked for, but JAX sees none (its backend here is "
            f"{backend}): install the CUDA build of JAX with pip install -e \".[cuda]\", "
            "or pass --cpu to train on the host's CPUs")


def child_commands(processes: int, run_args: list[str], port: int, devices_per_process: int = 1,
                   heartbeat_timeout: int | None = None, module: str = "experiments.run",
                   gpus: list[str] | None = None) -> list[tuple[list[str], dict]]:
    """``(argv, env)`` of each process: ``python -m MODULE <run_args> --distributed
    --coordinator 127.0.0.1:PORT --num-processes N --process-id I``."""
    gpus = _visible_gpus() if gpus is None else gpus
    if gpus and len(gpus) < processes * devices_per_process:
        raise ValueError(f"{processes} processes x {devices_per_process} GPU(s) need "
                         f"{processes * devices_per_process} GPUs; {len(gpus)} are visible "
                         f"({','.join(gpus)})")
    out = []
    for i in range(processes):
        argv = [sys.executable, "-m", module, *run_args, "--distributed",
                "--coordinator", f"127.0.0.1:{port}", "--num-processes", str(processes),
                "--process-id", str(i)]
        if heartbeat_timeout is not None:
            argv += ["--heartbeat-timeout", str(heartbeat_timeout)]
        env = dict(os.environ)
        if gpus:
            env["CUDA_VISIBLE_DEVICES"] = ",".join(
                gpus[i * devices_per_process:(i + 1) * devices_per_process])
        else:
            flags = [f for f in env.get("XLA_FLAGS", "").split()
                     if not f.startswith("--xla_force_host_platform_device_count")]
            if devices_per_process > 1:
                flags.append(f"--xla_force_host_platform_device_count={devices_per_process}")
            env["XLA_FLAGS"] = " ".join(flags)
        out.append((argv, env))
    return out


def _describe(code: int) -> str:
    if code in (130, 143):
        return f"was interrupted (exit {code}, {signal.Signals(code - 128).name})"
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


def _exit_code(code: int) -> int:
    return 128 - code if code < 0 else code


def _die_with_parent() -> None:  # in each child, before exec: SIGTERM when the launcher dies
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the children outlive a killed launcher
        pass


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.launch", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cpu", action="store_true",
                   help="train on host CPU devices even where GPUs are visible")
    p.add_argument("--check-gpus", action="store_true",
                   help="only check that JAX sees the visible GPUs (exit 0) or say why not "
                        "(exit 2), and start nothing")
    p.add_argument("--processes", type=int, metavar="N",
                   help="how many processes train together")
    p.add_argument("--devices-per-process", type=int, default=1, metavar="D",
                   help="devices of each process: GPUs where there are, else host CPU devices "
                        "(default: 1)")
    p.add_argument("--port", type=int, default=None,
                   help="coordinator port on 127.0.0.1 (default: a free one)")
    p.add_argument("--grace", type=float, default=30.0, metavar="S",
                   help="seconds the other processes get to stop on their own after one fails, "
                        "before they are killed (default: 30)")
    p.add_argument("--heartbeat-timeout", type=int, default=None, metavar="S",
                   help="passed to each process (experiments.run --heartbeat-timeout)")
    p.add_argument("--module", default="experiments.run", help=argparse.SUPPRESS)
    p.add_argument("run_args", nargs=argparse.REMAINDER,
                   help="-- then the arguments of experiments.run")
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    run_args = args.run_args[1:] if args.run_args[:1] == ["--"] else args.run_args
    gpus = [] if args.cpu else _visible_gpus()
    if args.check_gpus:
        why = gpu_refusal(gpus) if gpus else "no GPU is visible (CUDA_VISIBLE_DEVICES, nvidia-smi)"
        if why:
            print(f"launch: {why}", file=sys.stderr)
            return 2
        return 0
    if args.processes is None:
        p.error("--processes is required")
    if args.processes < 1:
        p.error(f"--processes must be >= 1, got {args.processes}")
    if args.devices_per_process < 1:
        p.error(f"--devices-per-process must be >= 1, got {args.devices_per_process}")
    if args.port is not None and not 0 < args.port < 65536:
        p.error(f"--port must be in 1..65535, got {args.port}")
    if args.grace < 0:
        p.error(f"--grace must be >= 0, got {args.grace}")
    taken = [a for a in ("--distributed", "--coordinator", "--num-processes", "--process-id")
             if any(r == a or r.startswith(a + "=") for r in run_args)]
    if taken:
        p.error(f"{', '.join(taken)}: the launcher sets these for each process; leave them out")
    if gpus:
        why = gpu_refusal(gpus)
        if why:
            print(f"launch: {why}", file=sys.stderr)
            return 2
    port = args.port or free_port()
    try:
        commands = child_commands(args.processes, run_args, port, args.devices_per_process,
                                  args.heartbeat_timeout, args.module, gpus=gpus)
    except ValueError as e:
        p.error(str(e))

    # Each process in a session of its own: a Ctrl-C at the terminal reaches the
    # launcher alone, which passes it on once to every process.
    children = [subprocess.Popen(argv, env=env, preexec_fn=_die_with_parent,
                                 start_new_session=True) for argv, env in commands]
    print(f"launch: {len(children)} processes (pids "
          f"{', '.join(str(c.pid) for c in children)}), coordinator 127.0.0.1:{port}",
          file=sys.stderr, flush=True)
    received = []

    def forward(signum, frame):
        received.append(signum)
        for child in children:
            if child.poll() is None:
                child.send_signal(signum)

    previous = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    first_failure = None  # (process, code) of the first process to end with an error
    failed_at = None
    ended: set = set()
    try:
        while len(ended) < len(children):
            for i, child in enumerate(children):
                code = child.poll()
                if code is None or i in ended:
                    continue
                ended.add(i)
                if code == 0:
                    continue
                if first_failure is None:
                    first_failure, failed_at = (i, code), time.monotonic()
                if not received:  # (after a forwarded signal every process says why it stopped)
                    also = "; the other processes stop too" if first_failure[0] == i else ""
                    print(f"launch: process {i} (pid {child.pid}) {_describe(code)}{also}",
                          file=sys.stderr, flush=True)
            if failed_at is not None and time.monotonic() - failed_at > args.grace:
                for i, child in enumerate(children):
                    if child.poll() is None:
                        print(f"launch: process {i} (pid {child.pid}) still running "
                              f"{args.grace:g} s after process {first_failure[0]} stopped; "
                              "killing it", file=sys.stderr, flush=True)
                        child.kill()
                failed_at = None
            time.sleep(0.05)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for child in children:
            child.wait()
    return _exit_code(first_failure[1]) if first_failure else 0


if __name__ == "__main__":
    sys.exit(main())
