"""Train an agent on a delayed environment.

  python -m experiments.run --env humanoid --delay double_gaussian

runs DADAC with the paper's defaults (1e6 env steps, 1 update per env step,
3 x 256 GELU nets, batch 256, 10,000 warm-up steps). ``--preset official`` is
the configuration of the authors' code behind the paper's curves (20 envs, 1
update per 20 env steps for 1e6 updates, and its other choices; the critic
stays DSAC-T's), ``--preset fast`` a small configuration for the cheap
``pendulum`` env and quick checks.

The run directory (``--out``, default ``runs/<env>-<algo>-<delay>``) gets
config.json, train.csv / eval.csv / metrics.jsonl, TensorBoard events in
tb/, curve.png (refreshed at each evaluation), checkpoints/ and summary.md.
``--resume DIR`` continues a run from its newest intact checkpoint, exactly.
A run directory holds one run: a fresh run into one that holds a run is
refused (``--resume`` it, or ``--overwrite`` it), and a second process on the
same directory is refused while the first runs.

Checkpoints are written every ``--checkpoint-every`` env steps, at the end,
and on Ctrl-C (SIGINT) or SIGTERM, which save the last completed chunk and
exit.

Exit codes: 0 done; 2 a bad flag, value or run directory (nothing was
compiled or changed); 3 training stopped because a loss or parameter became
NaN or infinite (the newest checkpoint, from before, is kept); 130 / 143
interrupted by SIGINT / SIGTERM after saving a checkpoint.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import warnings

class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    pass


def build_parser() -> argparse.ArgumentParser:
    from dadac_jax import presets

    p = argparse.ArgumentParser(prog="python -m experiments.run", description=__doc__,
                                formatter_class=_Formatter)
    p.add_argument("--algo", default="dadac", help=f"algorithm: one of {', '.join(presets.algos())}")
    add_config_arguments(p)
    p.add_argument("--out", default=None, help="run directory [runs/<env>-<algo>-<delay>]")
    p.add_argument("--resume", default=None, metavar="DIR",
                   help="continue the run in DIR from its newest checkpoint (its config.json "
                        "supplies every flag not given)")
    p.add_argument("--overwrite", action="store_true",
                   help="start again in a run directory that holds a run, deleting that run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """The flags that make a TrainConfig (shared with ``experiments.compare``)."""
    from dadac_jax import presets
    from dadac_jax.networks import ACTIVATIONS, MATMUL_DTYPES
    from dadac_jax.train import WARMUP_ACTIONS

    p.add_argument("--env", default="humanoid", help="environment (see envs.names())")
    p.add_argument("--delay", default=None,
                   help="observation delay (shorthand for --obs-delay): gamma, double_gaussian, "
                        "uniform, none, fixed:K, uniform:LO:HI [default: double_gaussian]")
    p.add_argument("--obs-delay", default=None, help="observation delay, same forms as --delay")
    p.add_argument("--action-delay", default=None, help="action delay, same forms as --delay [default: none]")
    p.add_argument("--preset", default="paper", choices=sorted(presets.PRESETS),
                   help="defaults for every flag left unset: paper (the paper's table), "
                        "official (the authors' code: 20 envs, 1 update per 20 env steps for 1e6 "
                        "updates, discount one, alpha0 = e, log-std <= 0.5, target policy, exact "
                        "GELU, warm-up under the initial policy, eval every 50000 env steps; "
                        "its critic stays DSAC-T's) or fast (small nets and budget)")
    p.add_argument("--steps", type=int, default=None, help="env steps per seed [paper: 1000000]")
    p.add_argument("--num-envs", type=int, default=None, help="envs stepped together [paper: 1]")
    p.add_argument("--utd", type=float, default=None, help="gradient updates per env step [paper: 1]")
    p.add_argument("--seeds", type=int, default=1, help="independent seeds trained in one program (vmapped)")
    p.add_argument("--seed", type=int, default=0, help="first seed; seeds are seed..seed+seeds-1")
    p.add_argument("--eval-every", type=int, default=None, help="env steps between evaluations [paper: 10000]")
    p.add_argument("--eval-episodes", type=int, default=None, help="episodes per evaluation [paper: 10]")
    p.add_argument("--discount-mode", default=None, choices=("offset", "one"),
                   help="discount of offset k: gamma (one: the authors' code; 3.5x the final "
                        "return of offset on hopper) or gamma^max(k,1) (offset: the equations "
                        "as printed) [one]")
    p.add_argument("--warmup", type=int, default=None, help="env steps before learning [paper: 10000]")
    p.add_argument("--warmup-actions", default=None, choices=WARMUP_ACTIONS,
                   help="warm-up actions: uniform in [-1, 1], or the initial policy's "
                        "[paper: uniform; official: policy]")
    p.add_argument("--init-alpha", type=float, default=None,
                   help="initial temperature [paper: 0.2; official: e = 2.718...]")
    p.add_argument("--log-std-max", type=float, default=None,
                   help="upper clip of the actor's log-std [paper: 2; official: 0.5]")
    p.add_argument("--target-policy", default=None, action=argparse.BooleanOptionalAction,
                   help="draw the target's next actions from a Polyak-averaged actor "
                        "[paper: off; official: on]")
    p.add_argument("--target-policy-tau", type=float, default=None,
                   help="Polyak rate of the target actor [tau = 0.005]")
    p.add_argument("--activation", default=None, choices=sorted(ACTIVATIONS),
                   help="hidden activation; gelu is the tanh approximation, gelu_exact the "
                        "exact GELU [paper: gelu; official: gelu_exact]")
    p.add_argument("--batch-size", type=int, default=None, help="samples per update [paper: 256]")
    p.add_argument("--lr", type=float, default=None,
                   help="actor and critic learning rate [paper: 1e-4; fast: 1e-3]")
    p.add_argument("--bpql-delay", type=int, default=None,
                   help="BPQL's assumed constant delay [the rounded mean of the total delay]")
    p.add_argument("--hidden", default=None, help="hidden layer sizes, comma separated [paper: 256,256,256]")
    p.add_argument("--matmul-dtype", default=None, choices=MATMUL_DTYPES,
                   help="dense-layer matmul operands: float32, or bfloat16 with float32 "
                        "accumulation (faster on CPUs with AMX / AVX-512 BF16) [float32]")
    p.add_argument("--replay-size", type=int, default=None, help="replay capacity per seed [paper: 1000000]")
    p.add_argument("--episode-length", type=int, default=None, help="time limit (default: the env's own)")
    p.add_argument("--chunk-steps", type=int, default=None, help="env steps per compiled chunk [1000]")
    p.add_argument("--checkpoint-every", type=int, default=None, help="env steps between checkpoints [50000]")


def config_from_args(args, parser):
    """The TrainConfig the flags describe (preset first, then explicit flags)."""
    from dadac_jax import presets

    if args.resume:
        path = os.path.join(args.resume, "config.json")
        if not os.path.isfile(path):
            parser.error(f"--resume {args.resume}: no config.json there (not a run directory)")
        try:
            with open(path) as f:
                saved = json.load(f)
            base = presets.config_from_dict(saved)
        except (OSError, ValueError, TypeError, KeyError, AttributeError) as e:
            parser.error(f"{path} is not a readable run config: {e}")
    else:
        base = presets.make(args.preset, env=args.env, algo=args.algo)
    if args.resume and args.replay_size is not None:
        parser.error("--replay-size cannot change on --resume: the saved replay keeps its size")
    if args.delay is not None and args.obs_delay is not None:
        parser.error("give --delay or --obs-delay, not both (--delay is the observation delay)")
    obs_delay = args.obs_delay if args.obs_delay is not None else args.delay
    learner_changes = {}
    if args.discount_mode is not None:
        learner_changes["discount_mode"] = args.discount_mode
    if args.batch_size is not None:
        learner_changes["batch_size"] = args.batch_size
    if args.lr is not None:
        learner_changes.update(critic_lr=args.lr, actor_lr=args.lr)
    if args.bpql_delay is not None:
        learner_changes["bpql_delay"] = args.bpql_delay
    for flag in ("matmul_dtype", "init_alpha", "log_std_max", "target_policy",
                 "target_policy_tau", "activation"):
        if getattr(args, flag) is not None:
            learner_changes[flag] = getattr(args, flag)
    if args.hidden is not None:
        try:
            learner_changes["hidden_sizes"] = tuple(int(h) for h in args.hidden.split(","))
        except ValueError:
            parser.error(f"--hidden must be comma-separated integers, got {args.hidden!r}")
    if args.resume and args.algo != parser.get_default("algo"):
        learner_changes["algo"] = args.algo
    changes = {}
    if args.resume:
        if args.env != parser.get_default("env"):
            changes["env"] = args.env
    for flag, field in (("steps", "total_steps"), ("num_envs", "num_envs"), ("utd", "utd"),
                        ("eval_every", "eval_every"), ("eval_episodes", "eval_episodes"),
                        ("warmup", "warmup_steps"), ("warmup_actions", "warmup_actions"),
                        ("replay_size", "replay_size"),
                        ("episode_length", "episode_length"), ("chunk_steps", "chunk_steps"),
                        ("checkpoint_every", "checkpoint_every")):
        value = getattr(args, flag)
        if value is not None:
            changes[field] = value
    if not args.resume or args.seeds != parser.get_default("seeds"):
        changes["seeds"] = args.seeds
    if not args.resume or args.seed != parser.get_default("seed"):
        changes["seed"] = args.seed
    if obs_delay is not None:
        changes["obs_delay"] = obs_delay
    if args.action_delay is not None:
        changes["action_delay"] = None if args.action_delay.lower() == "none" else args.action_delay
    if changes.get("obs_delay", "x") is not None and str(changes.get("obs_delay", "x")).lower() == "none":
        changes["obs_delay"] = None
    learner = dataclasses.replace(base.learner, **learner_changes)
    config = dataclasses.replace(base, learner=learner, **changes)
    if args.resume:
        _note_replay_capacity(saved, config)
    return config


def _note_replay_capacity(saved: dict, config) -> None:
    """Says so when a resumed run keeps a replay of another size than a fresh
    run of its new budget would have (a saved replay is not resized)."""
    requested = saved.get("replay_size")
    if not isinstance(requested, int) or requested < 1:
        return
    fresh = max(1, min(requested, config.total_steps) // config.num_envs)
    if fresh != config.replay_per_env:
        print(f"note: the replay keeps the first run's capacity of {config.replay_per_env} "
              f"transitions per env (sized from its budget); a fresh run of {config.total_steps} "
              f"steps would hold {fresh}", file=sys.stderr)


def default_out(config) -> str:
    from dadac_jax import delays

    tag = delays.resolve(config.obs_delay).name.replace(":", "")
    if config.action_delay is not None:
        tag += "-act" + delays.resolve(config.action_delay).name.replace(":", "")
    return os.path.join("runs", f"{config.env}-{config.learner.algo}-{tag}")


def summary_table(config, rows, wall: float) -> str:
    import numpy as np

    evals = [r for r in rows if r["kind"] == "eval"]
    final = evals[-1] if evals else None
    best = max(evals, key=lambda r: r["return_mean"]) if evals else None
    trains = [r for r in rows if r["kind"] == "train"]
    sps = float(np.median([r["steps_per_s"] for r in trains[1:]])) if len(trains) > 1 else float("nan")
    lines = [
        "| algo | env | obs delay | action delay | steps | seeds | final eval (mean ± std) | best eval | steps/s | wall |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    from dadac_jax import delays
    fin = f"{final['return_mean']:.1f} ± {final['return_std']:.1f}" if final else "-"
    bst = f"{best['return_mean']:.1f} @ {best['step']}" if best else "-"
    lines.append(f"| {config.learner.algo} | {config.env} | {delays.resolve(config.obs_delay).name} | "
                 f"{delays.resolve(config.action_delay).name} | {config.total_steps} | {config.seeds} | "
                 f"{fin} | {bst} | {sps:.0f} | {wall:.0f} s |")
    return "\n".join(lines)


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    return f"warning: {message}\n"


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    warnings.formatwarning = _one_line_warning  # for a terminal, not a traceback-like trail
    from dadac_jax import compile_cache, presets

    if args.algo not in presets.algos():
        parser.error(f"unknown --algo {args.algo!r}; valid: {', '.join(presets.algos())}")
    try:
        config = config_from_args(args, parser)
    except (ValueError, TypeError) as e:
        parser.error(str(e))
    out = args.resume or args.out or default_out(config)
    compile_cache.enable()

    print(f"training {config.learner.algo} on {config.env}: {config.total_steps} steps x "
          f"{config.seeds} seed(s), {config.num_envs} env(s), utd {config.utd:g}; run directory {out}",
          file=sys.stderr)
    t0 = time.time()
    rows, code = train_or_exit_code(config, out=out, resume=bool(args.resume),
                                    overwrite=args.overwrite, progress=not args.no_progress)
    if code:
        return code
    table = summary_table(config, rows, time.time() - t0)
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write(table + "\n")
    print(table)
    return 0


def train_or_exit_code(config, what: str = "", after_interrupt: str = "", **train_kwargs):
    """Runs ``train()``; ``(rows, 0)``, or ``(None, exit code)`` with the error
    printed: 2 for a :class:`~dadac_jax.errors.ConfigError`, 3 for a
    :class:`~dadac_jax.errors.NonFiniteError`, 130 / 143 for an interrupt.
    ``what`` prefixes error messages; ``after_interrupt`` follows the
    interrupt message."""
    from dadac_jax import train as train_lib
    from dadac_jax.errors import ConfigError, NonFiniteError, TrainingInterrupted

    try:
        _, _, rows = train_lib.train(config.env, config, **train_kwargs)
        return rows, 0
    except (ConfigError, NonFiniteError) as e:
        print(f"error: {what}{e}", file=sys.stderr)
        return None, 2 if isinstance(e, ConfigError) else 3
    except TrainingInterrupted as e:
        print(f"\n{e}{after_interrupt}", file=sys.stderr)
        return None, e.exit_code
    except KeyboardInterrupt:
        print(f"\ninterrupted before training started: nothing to save{after_interrupt}",
              file=sys.stderr)
        return None, 130


def exit_process(code: int) -> None:
    """Exits with ``code``. After an interrupt the chunk that was in flight may
    still be running; the checkpoint and logs are written, so the process
    leaves at once instead of waiting for that computation at shutdown."""
    if code in (130, 143):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    exit_process(main())
