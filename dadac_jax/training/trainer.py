"""The trainer: ``train(env, config, out=...)`` runs a config's compiled
programs on the host, with its run directory, checkpoints, logs, signals
and progress.

The trainer's parts, one concept a module:

* :mod:`dadac_jax.config`: what to train (``TrainConfig``, presets);
* :mod:`dadac_jax.training.programs`: the pure programs (``make_train`` gives ``init``
  and ``run_chunk``; ``make_evaluate``; the env-to-replay adapter);
* :mod:`dadac_jax.training.layout`: the data-parallel mesh and shardings;
* :mod:`dadac_jax.training.memory`: the memory estimate and the refusal of a run that
  cannot fit;
* :mod:`dadac_jax.training.compiling`: ``compile_programs``, with the program store;
* :mod:`dadac_jax.training.host_loop`: the same programs for a Gymnasium env,
  which steps on the host (``compile_host_programs``);
* this module: the host loop (chunks, evaluations, checkpoints, the
  NaN stop, interrupts). Its names above are re-exported here.
"""

from __future__ import annotations

import dataclasses
import errno
import os
import time
import warnings
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from dadac_jax.training import distributed, evaluation, host_loop
from dadac_jax.training.compiling import Programs, compile_programs
from dadac_jax.config import INT32_MAX, WARMUP_ACTIONS, TrainConfig
from dadac_jax.core.errors import CheckpointError, ConfigError, NonFiniteError, TrainingInterrupted, option
from dadac_jax.training.layout import make_mesh, shardings
from dadac_jax.training.memory import check_memory, memory_estimate, total_memory_bytes
from dadac_jax.training.programs import ChunkMetrics, Components, TrainState, build, example_transition, make_evaluate, make_train, transition_from_step
from dadac_jax.runfiles import checkpoint as ckpt_lib
from dadac_jax.runfiles import space
from dadac_jax.runfiles.stop_signals import StopSignals
from dadac_jax.runfiles.storage import StorageFault

#: What this module's users import from it (the trainer's parts live in
#: programs, layout, memory and compiling; they are re-exported here).
__all__ = [
    "train", "TrainConfig", "WARMUP_ACTIONS", "INT32_MAX", "TrainState", "ChunkMetrics",
    "Components", "make_train", "make_evaluate", "build", "transition_from_step",
    "example_transition", "compile_programs", "Programs", "make_mesh", "shardings",
    "memory_estimate", "total_memory_bytes", "check_memory",
]


def train(env, config: Optional[TrainConfig] = None, *, out: Optional[str] = None,
          resume: bool = False, overwrite: bool = False, progress: bool = True, devices=None,
          log_fn=None, handle_signals: bool = True):
    """Trains and returns ``(make_policy, params, metrics)``.

    Args:
      env: a registered env name (``gym:<id>`` for a Gymnasium env, stepped
        on the host, :mod:`dadac_jax.training.host_loop`), an env object (the
        delayed env from ``dadac_envs.make``), or a Gymnasium env: a callable
        making the undelayed env (called once per env), or an env object
        with a registered spec (rebuilt from it); a name overrides
        ``config.env``.
      config: a :class:`TrainConfig` (defaults: the paper's).
      out: run directory for config, metrics, curve and checkpoints; None
        keeps everything in memory (no checkpoints). One run per directory:
        it is locked while training (:mod:`dadac_jax.runfiles.run_dir`), and a fresh
        run into a directory that holds a run is refused unless ``overwrite``.
      resume: continue from the newest intact checkpoint in ``out``.
      overwrite: delete the run in ``out`` first and start again.
      progress: show a progress bar (env steps, steps/s, last eval, ETA).
      devices: devices to shard envs and replay over (default: all of them;
        under ``jax.distributed`` every process's, see :mod:`dadac_jax.training.distributed`).
      handle_signals: SIGINT and SIGTERM stop the run after saving the last
        completed chunk (from the main thread only; see
        :mod:`dadac_jax.runfiles.stop_signals`).

    Under ``jax.distributed`` every process calls ``train`` with the same
    arguments: each steps its own envs and holds its own replay rows (or its
    own seeds), process 0 alone holds the run directory and writes the logs
    and progress, every process writes its shards of each checkpoint, and a
    signal to any process stops all of them after the same chunk.

    Checkpoints are written every ``config.checkpoint_every`` env steps, at
    the end and on SIGINT / SIGTERM. The state of the chunk in flight is never
    waited for nor saved: the trainer keeps the last completed chunk's state
    (the chunk program does not donate its input, so two states are alive).

    Raises:
      ConfigError (and its kinds, from :mod:`dadac_jax.core.errors`): before
        anything is compiled: a bad config, a run directory in use or holding
        another run, no intact checkpoint, a checkpoint of another config, a
        run that cannot fit in memory.
      TrainingInterrupted: after SIGINT / SIGTERM, once the checkpoint is written.
      NonFiniteError: a seed's losses or parameters became NaN or infinite;
        the newest (finite) checkpoint is kept.
      StorageError: a file of the run could not be written (a full, read-only
        or vanished file system), or the first checkpoint would not fit; what
        is on disk is intact and the message says how to go on. The final
        checkpoint of a finished run is verified before ``train`` returns.

    Returns:
      make_policy: ``make_policy(params, deterministic=True) -> f(obs, key=None,
        info=None)`` for one seed's params (index the seed axis of
        ``params``): the action for the delayed env state's ``obs``; the
        baselines also read its ``info`` (the last actions sent), so pass
        ``info=state.info`` there.
      params: the acting (actor) params of every seed, leading axis = seed.
      metrics: the list of logged rows (train and eval).
    """
    from dadac_jax.runfiles import run_dir as run_dir_lib

    config = config or TrainConfig()
    env_obj = None
    if isinstance(env, str):
        if env != config.env:
            config = dataclasses.replace(config, env=env)
    elif env is not None:
        env_obj = env
        if host_loop.is_host_env(env):  # a Gymnasium env, or a callable making one
            config = dataclasses.replace(config, env=host_loop.host_env_name(env))
    if resume and not out:
        raise ConfigError("resume needs a run directory (out)")
    held = []  # process 0 alone holds the run directory; a refusal there is raised everywhere
    if out:
        try:
            distributed.from_primary(lambda: held.append(
                run_dir_lib.open_run_dir(out, resume=resume, overwrite=overwrite)))
        except StorageFault as fault:
            ckpt_dir = os.path.join(out, "checkpoints")
            raise space.storage_error(fault, out, ckpt_dir, None) from None
    run = held[0] if held else None
    try:
        state, c, rows = _train_loop(config, env_obj, out, resume, progress, devices, log_fn,
                                     handle_signals)
    finally:
        if run is not None:
            run.close(remove_if_unused=True)
    learner = c.learner
    acting = jax.vmap(learner.acting_params)(state.learner)

    def make_policy(params, deterministic: bool = True):
        def policy(obs, key=None, info=None):
            return evaluation.act_on_obs(learner, params, obs, info, key, deterministic,
                                         missing_history=f"{config.learner.algo}: pass "
                                         "info=state.info")
        return policy

    return make_policy, acting, rows


def _finite_groups(learner_state) -> dict:
    """Whether each seed's values are all finite, per group of the learner
    state (``params.actor``, ``params.critic``, ``target_critic``, ...): bool ``[S]``."""
    groups: dict = {}
    for path, x in jax.tree_util.tree_flatten_with_path(learner_state)[0]:
        if not jnp.issubdtype(x.dtype, jnp.inexact) or x.size == 0:
            continue
        names = [str(getattr(k, "name", getattr(k, "key", getattr(k, "idx", k)))) for k in path]
        name = ".".join(names[:2]) if names[0] == "params" and len(names) > 1 else names[0]
        ok = jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1)
        groups[name] = ok & groups[name] if name in groups else ok
    return groups


def _first_nonfinite(losses: dict, finite_params: dict) -> Optional[tuple[int, str]]:
    """``(seed index, quantity)`` of the first non-finite loss or parameter group."""
    for name, values in losses.items():
        bad = np.nonzero(~np.isfinite(np.asarray(values, np.float64)))[0]
        if bad.size:
            return int(bad[0]), f"{name} ({float(np.asarray(values)[bad[0]])})"
    for name, ok in finite_params.items():
        bad = np.nonzero(~np.asarray(ok))[0]
        if bad.size:
            return int(bad[0]), f"parameters {name}"
    return None


def _wait_ready(tree, stop: Optional[StopSignals]) -> bool:
    """Waits for every array of ``tree``; False (without waiting further) as
    soon as a stop signal has arrived (never with ``stop`` None)."""
    leaves = jax.tree.leaves(tree)
    pause = 0.001
    while not all(x.is_ready() for x in leaves):
        if stop is not None and stop.signum is not None:
            return False
        time.sleep(pause)
        pause = min(2 * pause, 0.05)
    return True


def _train_loop(config: TrainConfig, env_obj, out, resume, progress, devices, log_fn,
                handle_signals):
    """The host side of :func:`train` once its run directory is held."""
    config_dict = config.to_dict()
    ckpt_dir = os.path.join(out, "checkpoints") if out else None
    processes = distributed.process_count()
    primary = distributed.is_primary()
    start_step = None
    if resume:  # verified by process 0 before anything compiles, the answer shared
        start_step = distributed.from_primary(
            lambda: _resume_step(config, config_dict, out, ckpt_dir, processes))
    needed = []  # a checkpoint's bytes, from the state's shapes

    def check_state(state_shape):
        needed.append(ckpt_lib.checkpoint_bytes(state_shape))
        if ckpt_dir and primary:
            space.check_space(ckpt_dir, needed[0], out, resume)

    if host_loop.is_host_env(config.env if env_obj is None else env_obj):
        progs = host_loop.compile_host_programs(config, env_obj, devices, check_state=check_state)
    else:
        progs = compile_programs(config, env_obj, devices, check_state=check_state)
    try:
        return _run(config, config_dict, progs, out, ckpt_dir, resume, start_step, progress,
                    log_fn, handle_signals, processes, primary, needed[0])
    except StorageFault as fault:
        raise space.storage_error(fault, out, ckpt_dir, needed[0]) from None
    finally:
        progs.close()


def _run(config, config_dict, progs, out, ckpt_dir, resume, start_step, progress, log_fn,
         handle_signals, processes, primary, needed):
    """The chunks of :func:`train`, from its compiled programs."""
    from dadac_jax.runfiles.progress import Progress

    state = _first_state(progs, ckpt_dir, start_step) if resume else progs.init()
    host = _Host(config, config_dict, progs, out, ckpt_dir, resume, start_step, log_fn,
                 processes, primary)
    watch = space.SpaceWatch(ckpt_dir if primary else None, needed)
    step = int(state.step)
    last_eval = next((r["return_mean"] for r in reversed(host.rows) if r["kind"] == "eval"), None)
    seeds_note = f" ({config.seeds} seeds)" if config.seeds > 1 else ""
    bar = Progress(config.total_steps, initial=step, enabled=progress and primary,
                   desc=f"{config.learner.algo} {config.env}{seeds_note}")
    with StopSignals(handle_signals) as stop:
        agreed = None  # the stop signal every process agreed on (one process: its own)

        def stop_requested():  # every process asks at the same point of the loop
            nonlocal agreed
            agreed = distributed.first_signal(stop.signum)
            return agreed is not None

        try:
            if config.eval_every and step == 0 and not any(
                    r["kind"] == "eval" and r["step"] == 0 for r in host.rows):
                last_eval = host.evaluate(state, 0)  # the untrained policy: where the curve starts
            while step < config.total_steps and not stop_requested():
                t0 = time.perf_counter()
                # ``state``, the last completed chunk, stays valid; a host chunk stops at a signal
                pending, m = progs.run_chunk(state, stop) if progs.on_host else progs.run_chunk(state)
                # One process stops waiting at a signal; several finish the chunk together
                # (its collectives need them all) and stop after it, at the next agreement.
                if pending is None or not _wait_ready((pending.step, m),
                                                      stop if processes == 1 else None):
                    break
                m = distributed.fetch(m)
                dt = time.perf_counter() - t0
                new_step = int(pending.step)
                which = host.throughput.add_chunk(step, new_step, dt)
                losses = host.log_chunk(state, pending, new_step, m, dt, which)
                host.check_finite(losses, pending, new_step)
                state, prev_step, step = pending, step, new_step
                last_eval = host.evaluate_and_save(state, prev_step, step, last_eval)
                watch.check(host.next_save(step))
                now = "learning" if step >= config.warmup_steps else "warmup"
                bar.update(step, which=now if config.warmup_steps else "",
                           steps_per_s=host.throughput.rate(now) or (config.steps_per_chunk / dt),
                           last_eval=last_eval, eta=host.throughput.eta(step, host.remaining(step)))
            signum = stop.signum if processes == 1 else agreed
            if signum is not None and step < config.total_steps:
                bar.close()
                host.interrupted(state, step, signum)
            host.verify_final(step)
        except BaseException:
            bar.close()
            host.close(quiet=True)  # the error in flight is the report
            raise
        bar.close()
        host.close()
    return state, progs.components, host.rows


def _resume_step(config: TrainConfig, config_dict: dict, out, ckpt_dir, processes: int) -> int:
    """The step of the newest intact checkpoint of ``out``, checked against
    ``config`` before anything compiles (a wrong directory fails at once)."""
    step, record = ckpt_lib.newest_intact(ckpt_dir)
    if config.total_steps < step:
        raise ConfigError(f"the run in {out} is already at step {step}: "
                          f"{option('total_steps', str(config.total_steps), str(config.total_steps))} "
                          "is below it (give more steps to train longer)")
    ckpt_lib.check_compatible(record["config"], config_dict, path=f"{ckpt_dir}/step_{step}")
    ckpt_lib.check_processes(record, processes, path=f"{ckpt_dir}/step_{step}")
    return step


def _first_state(progs: Programs, ckpt_dir, start_step) -> TrainState:
    """The state restored from the checkpoint at ``start_step``."""
    try:
        return TrainState(*ckpt_lib.restore(ckpt_dir, start_step, progs.state_shape))
    except Exception as e:  # verified bytes that are not this run's state
        raise CheckpointError(f"checkpoint {ckpt_dir}/step_{start_step} is intact but does not "
                              f"restore into this run's state: {e}") from e


class _Host:
    """A run's host-side records: its rows and log, evaluations,
    checkpoints and throughput (process 0 alone writes the log)."""

    def __init__(self, config: TrainConfig, config_dict: dict, progs: Programs, out, ckpt_dir,
                 resume: bool, start_step, log_fn, processes: int, primary: bool):
        from dadac_jax.runfiles import run_log
        from dadac_jax.runfiles.progress import Throughput

        self.config, self.config_dict, self.out, self.ckpt_dir = config, config_dict, out, ckpt_dir
        self.log_fn, self.processes, self.primary = log_fn, processes, primary
        self.evaluate_fn = progs.evaluate
        self.log = run_log.RunLog(out, self.config_dict, resume_step=start_step, title=config.env,
                                  label=_label(config)) if out and self.primary else None
        self.rows: list[dict] = list(self.log.rows) if self.log else []
        if resume and not primary:
            # the same rows as process 0's log (which warns of a cut line)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.rows = run_log.read_rows(out, up_to_step=start_step)
        self.saved_step = start_step
        self.throughput = Throughput(config.warmup_steps, config.total_steps)
        self.delay_truth = _delay_truth(progs.components.env, config)
        self.finite_groups = jax.jit(_finite_groups)

    def emit(self, row: dict) -> None:
        self.rows.append(row)
        if self.log:
            self.log.log(row)
        if self.log_fn:
            self.log_fn(row)

    def save(self, completed: TrainState) -> None:
        """A checkpoint of ``completed`` (none without a run directory)."""
        if self.ckpt_dir:
            t0 = time.perf_counter()
            if self.saved_step is not None and self.primary and not os.path.isdir(self.ckpt_dir):
                warnings.warn(f"the checkpoint folder {self.ckpt_dir} is gone (its checkpoint of "
                              f"step {self.saved_step} with it): writing step {int(completed.step)} "
                              "there anew", stacklevel=2)
            ckpt_lib.save(self.ckpt_dir, int(completed.step), completed,
                          {"config": self.config_dict, "processes": self.processes})
            self.saved_step = int(completed.step)
            self.throughput.add_host("checkpoint", time.perf_counter() - t0)

    def evaluate(self, state: TrainState, step: int) -> float:
        """Evaluates ``state``'s policies at env step ``step``, logs the row,
        returns the mean return over seeds."""
        t0 = time.perf_counter()
        key = evaluation.evaluation_key(self.config.seed, step)
        # with a drifting delay, evaluated under the delay in force at ``step``
        at = (jnp.int32(step),) if self.config.obs_switch is not None else ()
        returns = distributed.fetch(self.evaluate_fn(state.learner, key, *at))  # [S, E]
        per_seed = returns.mean(axis=1)
        self.emit({"kind": "eval", "step": step, "return_mean": float(per_seed.mean()),
                   "return_std": float(per_seed.std()), "returns": per_seed.tolist()})
        self.throughput.add_host("eval", time.perf_counter() - t0)
        return float(per_seed.mean())

    def evaluate_and_save(self, state: TrainState, prev_step: int, step: int, last_eval):
        """The evaluation and checkpoint due after a chunk from ``prev_step``
        to ``step`` (crossing a multiple of the period, or at the end);
        returns the newest evaluation's mean return."""
        config = self.config
        crossed = lambda every: every and (step // every > prev_step // every)  # noqa: E731
        if config.eval_every and (crossed(config.eval_every) or step >= config.total_steps):
            last_eval = self.evaluate(state, step)
        if crossed(config.checkpoint_every) or step >= config.total_steps:
            self.save(state)
        return last_eval

    def remaining(self, step: int) -> dict:
        """The evaluations and checkpoints still to come after ``step``."""
        config = self.config

        def count(every):
            if step >= config.total_steps:
                return 0
            if not every:
                return 1
            return config.total_steps // every - step // every + (config.total_steps % every != 0)
        return {"eval": count(config.eval_every) if config.eval_every else 0,
                "checkpoint": count(config.checkpoint_every) if self.ckpt_dir else 0}

    def log_chunk(self, state: TrainState, pending: TrainState, new_step: int, m: ChunkMetrics,
                  dt: float, which: str) -> dict:
        """Logs the train row of the chunk from ``state`` to ``pending`` (at
        ``new_step``; ``m`` fetched, ``dt`` seconds, ``which`` phase);
        returns its losses."""
        config = self.config
        episodes = np.asarray(m.episodes)
        finished = episodes > 0
        returns = np.asarray(m.return_sum)[finished] / episodes[finished]
        row = {"kind": "train", "step": new_step, "updates": int(pending.updates),
               "phase": which,
               "steps_per_s": config.steps_per_chunk * config.seeds / dt,
               "updates_per_s": (int(pending.updates) - int(state.updates)) * config.seeds / dt,
               "seconds": dt, "episodes": int(episodes.sum()),
               "train_return": float(returns.mean()) if returns.size else None}
        losses = m.learner if int(pending.updates) > 0 else {}
        row.update({k: float(np.mean(v)) for k, v in losses.items()})
        if m.delay_pmf is not None:
            row.update(_delay_row(np.asarray(m.delay_pmf), self.delay_truth, new_step))
        self.emit(row)
        return losses

    def check_finite(self, losses: dict, pending: TrainState, new_step: int) -> None:
        """Raises NonFiniteError at the first non-finite loss or parameter of a seed."""
        bad = _first_nonfinite(losses, distributed.fetch(self.finite_groups(pending.learner)))
        if bad is not None:
            seed, quantity = bad
            saved_step = self.saved_step
            kept = (f"the newest checkpoint, step {saved_step} in {self.ckpt_dir}, holds finite "
                    "values" if saved_step is not None else "no checkpoint had been written")
            raise NonFiniteError(
                f"non-finite {quantity} in seed {seed} (PRNG seed {self.config.seed + seed}) "
                f"after step {new_step}: training stopped; {kept}",
                seed=seed, step=new_step, quantity=quantity, checkpoint_step=saved_step)

    def interrupted(self, state: TrainState, step: int, signum: int):
        """Saves ``state`` (unless saved at ``step``) and raises TrainingInterrupted."""
        ckpt_dir, out = self.ckpt_dir, self.out
        if ckpt_dir and self.saved_step != step:
            self.save(state)
        message = (f"interrupted: checkpoint saved at step {step} in {out}; continue with "
                   f"{option('resume', 'True', out)}" if ckpt_dir else
                   f"interrupted at step {step}: no run directory, nothing saved")
        raise TrainingInterrupted(message, signum=signum,
                                  step=step if ckpt_dir else None, run_dir=out)

    def next_save(self, step: int) -> Optional[int]:
        """The step of the next checkpoint after ``step`` (None: no more)."""
        config = self.config
        if not self.ckpt_dir or step >= config.total_steps:
            return None
        every = config.checkpoint_every
        return min(config.total_steps, (step // every + 1) * every) if every else config.total_steps

    def verify_final(self, step: int) -> None:
        """Re-reads the final checkpoint of a finished run against its record:
        a run whose last save did not land does not end as done."""
        if not (self.ckpt_dir and self.primary and step >= self.config.total_steps):
            return
        try:
            ckpt_lib.verify(self.ckpt_dir, step)
        except ckpt_lib.DamagedCheckpoint as e:
            raise StorageFault(f"the final checkpoint, step {step}", self.ckpt_dir,
                               f"it does not read back as written ({e})", errno.EIO) from None

    def close(self, quiet: bool = False) -> None:
        if self.log:
            self.log.close(quiet=quiet)


def _delay_truth(env, config: TrainConfig):
    """``step -> the env's true total-delay PMF over 0..max_delay`` (longer
    totals in the last offset) at env step ``step``, for the logs of an
    estimated delay; None without an estimate or for an env that does not
    say its delays (one delayed by nature reports arrivals, not its PMF)."""
    from dadac_jax.agent import delay_estimation

    if not config.learner.estimated_delay or not hasattr(env, "total_delay") \
            or getattr(env, "reports_delays", False):
        return None
    k, q = config.learner.max_delay, config.pair_loss

    def folded(total):  # a pair with a lost packet counts past the window, as the estimator counts it
        pmf = (1.0 - q) * np.asarray(total.pmf, np.float64)
        return np.asarray(delay_estimation.fold(delay_estimation.with_lost(pmf, q or None, k), k))

    if getattr(env, "obs_delay_switch", None) is None:
        truth = folded(env.total_delay)
        return lambda step: truth
    return lambda step: folded(env.total_delay_at(config.env_clock(step)))


def _delay_row(estimates: np.ndarray, truth, step: int) -> dict:
    """What a train row logs of the estimated total delay ``[S, K + 1]``: the
    PMF (``delay_pmf``, mean over seeds), its mean and, when the truth is
    known, the total variation to it (``delay_tv``, mean over seeds) and the
    true mean."""
    from dadac_jax.agent import delay_estimation

    row = {"delay_pmf": [float(p) for p in np.mean(estimates, axis=0)],
           "delay_mean": float(np.mean(delay_estimation.mean_delay(estimates)))}
    if truth is not None:
        true = truth(step)
        row["delay_tv"] = float(np.mean(delay_estimation.total_variation(estimates, true)))
        row["true_delay_mean"] = float(delay_estimation.mean_delay(true))
    return row


def _label(config: TrainConfig) -> str:
    """``dadac, obs delay gamma`` (``, action delay ...`` when there is one)."""
    label = f"{config.learner.algo}, obs delay {config.delays.obs.name}"
    if config.action_delay is not None:
        label += f", action delay {config.delays.action.name}"
    return label
