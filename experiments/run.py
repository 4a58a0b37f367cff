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

After training, ``python -m experiments.evaluate RUN_DIR`` evaluates the
policy (under its own delays or others) and ``--render`` shows it moving;
``dadac_jax.load_policy(RUN_DIR)`` loads it in Python.

``--list`` prints the environments (observation and action sizes, episode
length), the delay distributions (support, mean) and the algorithms.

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

from experiments._startup import quiet_dependencies


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Help with one default per flag: ``(default: X)`` is appended only where
    the flag has a real default (not None, not a bare switch's False) and its
    help does not state one already in ``[...]`` (``[paper: 256]``: the
    default that the preset gives)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "[" in text or "%(default)" in text or not _has_real_default(action):
            return text
        return text + " (default: %(default)s)"


def _has_real_default(action: argparse.Action) -> bool:
    default = action.default
    if default is None or default is argparse.SUPPRESS:
        return False
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
        return False  # a switch: its default is its absence
    if isinstance(default, (list, tuple)) and not default:
        return False  # an empty append list
    return bool(action.option_strings) or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE)


def _lower(name: str) -> str:
    return name.strip().lower()


def _short(value) -> str:
    """A config value as a flag would take it: ``64,64``, ``1e-3``, ``20000``."""
    if isinstance(value, (list, tuple)):
        return ",".join(_short(v) for v in value)
    if isinstance(value, float) and value and abs(value) < 1e-2:
        mantissa, exponent = f"{value:e}".split("e")
        return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def preset_changes(preset: str, base: str = "paper") -> str:
    """What ``preset`` changes from ``base``, in one line, from the configs
    themselves (``hidden_sizes 64,64, batch_size 64, lr 1e-3, ...``)."""
    from dadac_jax import checkpoint, presets

    a, b = presets.make(base).to_dict(), presets.make(preset).to_dict()
    diffs = {key: new for key, _, new in checkpoint.config_differences(a, b)}
    diffs.update({key: b[key] for key in checkpoint.RESUMABLE_FIELDS  # budgets, schedules
                  if key in a and a[key] != b.get(key)})
    diffs.pop("replay_capacity_per_env", None)  # derived from replay_size and the budget
    if "learner.critic_lr" in diffs and diffs.get("learner.actor_lr") == diffs["learner.critic_lr"]:
        diffs["learner.lr"] = diffs.pop("learner.critic_lr")  # what --lr sets
        del diffs["learner.actor_lr"]
    order = ["learner." + k for k in ("hidden_sizes", "lr", *b["learner"])] + list(b)
    keys = sorted(diffs, key=lambda k: order.index(k) if k in order else len(order))
    return ", ".join(f"{k.removeprefix('learner.')} {_short(diffs[k])}" for k in keys)


def build_parser() -> argparse.ArgumentParser:
    from dadac_jax import presets

    p = argparse.ArgumentParser(prog="python -m experiments.run", description=__doc__,
                                formatter_class=_Formatter)
    p.add_argument("--algo", default="dadac", choices=presets.algos(),
                   help="algorithm (--list describes each)")
    add_config_arguments(p)
    p.add_argument("--out", default=None, help="run directory [runs/<env>-<algo>-<delay>]")
    p.add_argument("--resume", default=None, metavar="DIR",
                   help="continue the run in DIR from its newest checkpoint (its config.json "
                        "supplies every flag not given)")
    p.add_argument("--overwrite", action="store_true",
                   help="start again in a run directory that holds a run, deleting that run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--list", action="store_true",
                   help="print the environments (observation and action sizes, default episode "
                        "length), the delay distributions (support, mean) and the algorithms, "
                        "then exit")
    return p


def list_lines():
    """The lines of ``--list``: envs, delays, algorithms (one line each)."""
    import envs
    from dadac_jax import delays
    from dadac_jax.learner import ALGO_DESCRIPTIONS, ALGOS

    yield "environments (--env): observation size, action size, default episode length, simulator"
    for name in envs.names():
        info = envs.describe(name)
        yield (f"  {name:<12} obs {info.obs_size:<4} action {info.action_size:<3} "
               f"episode {info.episode_length:<5} {info.kind}")
    yield ("delays (--delay, --obs-delay, --action-delay), in agent steps: support min..max, "
           "mean")
    for name in delays.PRESETS:
        d = delays.get(name)
        support = f"{int(d.support.min())}..{int(d.support.max())}"
        yield f"  {name:<16} {support:<6} mean {float(d.mean):.3f}"
    yield "  fixed:K          a constant delay of K steps (K..K, mean K)"
    yield "  uniform:LO:HI    uniform over LO..HI (mean (LO + HI) / 2)"
    yield "algorithms (--algo):"
    for name in ALGOS:
        yield f"  {name:<14} {ALGO_DESCRIPTIONS[name]}"


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """The flags that make a TrainConfig (shared with ``experiments.compare``)."""
    import envs
    from dadac_jax import delays, presets
    from dadac_jax.networks import ACTIVATIONS, MATMUL_DTYPES
    from dadac_jax.train import WARMUP_ACTIONS

    p.add_argument("--env", default="humanoid", choices=envs.names(), type=_lower,
                   help="environment (experiments.run --list gives their sizes)")
    default_delay = presets.make("paper").delays.obs.name
    p.add_argument("--delay", default=None,
                   help=f"observation delay (shorthand for --obs-delay): {', '.join(delays.names())} "
                        f"(experiments.run --list gives their means) [default: {default_delay}]")
    p.add_argument("--obs-delay", default=None, help="observation delay, same forms as --delay")
    p.add_argument("--action-delay", default=None, help="action delay, same forms as --delay [default: none]")
    p.add_argument("--preset", default="paper", choices=sorted(presets.PRESETS),
                   help="defaults for every flag left unset: paper (the paper's table), "
                        "official (the authors' code: 20 envs, 1 update per 20 env steps for 1e6 "
                        "updates, discount one, alpha0 = e, log-std <= 0.5, target policy, exact "
                        "GELU, warm-up under the initial policy, eval every 50000 env steps; "
                        "its critic stays DSAC-T's) or fast (small nets and budget: "
                        f"{preset_changes('fast')})")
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
    p.add_argument("--episode-length", type=int, default=None,
                   help="time limit [the env's own: experiments.run --list]")
    p.add_argument("--chunk-steps", type=int, default=None, help="env steps per compiled chunk [1000]")
    p.add_argument("--checkpoint-every", type=int, default=None, help="env steps between checkpoints [50000]")


def config_from_args(args, parser, algo=None):
    """The TrainConfig the flags describe (preset first, then explicit flags);
    ``algo`` overrides ``--algo`` (``experiments.compare`` runs each of its
    ``--algos``). A parser without ``--resume`` makes fresh configs."""
    from dadac_jax import presets

    algo = args.algo if algo is None else algo
    resume = getattr(args, "resume", None)
    args = argparse.Namespace(**{**vars(args), "algo": algo, "resume": resume})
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
    tag = config.delays.obs.name.replace(":", "")
    if config.action_delay is not None:
        tag += "-act" + config.delays.action.name.replace(":", "")
    return os.path.join("runs", f"{config.env}-{config.learner.algo}-{tag}")


def summary_table(config, rows, wall: float) -> str:
    from dadac_jax.results import format_mean_std, phase_rates

    evals = [r for r in rows if r["kind"] == "eval"]
    final = evals[-1] if evals else None
    best = max(evals, key=lambda r: r["return_mean"]) if evals else None
    rates = phase_rates(config, rows)
    learning, warmup = rates["learning"], rates["warmup"]
    final_name = "final eval" + (" (mean ± std over seeds)" if config.seeds > 1 else "")
    lines = [
        f"| algo | env | obs delay | action delay | steps | seeds | {final_name} | best eval | "
        "learning env steps/s | updates/s | warm-up env steps/s | wall |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    fin = format_mean_std(final["return_mean"], final["return_std"], config.seeds) if final else "-"
    bst = f"{best['return_mean']:.1f} @ {best['step']}" if best else "-"
    rate = lambda r, i: f"{r[i]:.0f}" if r else "-"  # noqa: E731
    lines.append(f"| {config.learner.algo} | {config.env} | {config.delays.obs.name} | "
                 f"{config.delays.action.name} | {config.total_steps} | {config.seeds} | "
                 f"{fin} | {bst} | {rate(learning, 0)} | {rate(learning, 1)} | {rate(warmup, 0)} | "
                 f"{wall:.0f} s |")
    return "\n".join(lines)


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    return f"warning: {message}\n"


def main(argv=None) -> int:
    quiet_dependencies()  # before anything imports Brax: our output comes first
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list:
        for line in list_lines():
            print(line, flush=True)
        return 0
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
    print(f"evaluate or watch it: python -m experiments.evaluate {out} [--render FILE]",
          file=sys.stderr)
    return 0


#: The flag of each option the library's messages name (others: ``--<name>``).
OPTION_FLAGS = {"total_steps": "--steps", "warmup_steps": "--warmup", "learner.batch_size":
                "--batch-size", "learner.hidden_sizes": "--hidden"}


def flag_name(name: str, api_value: str = "", cli_value: str = "") -> str:
    """How the command line names an option of a library message (``--steps``,
    ``--resume DIR``): see :func:`dadac_jax.errors.option`."""
    flag = OPTION_FLAGS.get(name, "--" + name.rpartition(".")[2].replace("_", "-"))
    return f"{flag} {cli_value}" if cli_value else flag


def cli_message(error: BaseException) -> str:
    """The message of a library error, with its options named as flags."""
    from dadac_jax.errors import render

    if not error.args or not isinstance(error.args[0], str):
        return str(error)
    return render(error.args[0], flag_name)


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
        print(f"error: {what}{cli_message(e)}", file=sys.stderr)
        return None, 2 if isinstance(e, ConfigError) else 3
    except TrainingInterrupted as e:
        print(f"\n{cli_message(e)}{after_interrupt}", file=sys.stderr)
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
