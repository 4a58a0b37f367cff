"""End-to-end compiled trainer: delayed envs + replay + learner in one program.

One *iteration* is ``env_repeats`` vectorised steps of ``num_envs`` delayed
environments (the policy acts on the delayed observation), each inserted into
replay, followed by ``updates_per_iter`` gradient updates; the update-to-data
ratio is ``updates_per_iter / (env_repeats * num_envs)`` (default 1 update
per env step, as in the paper). ``run_chunk`` scans ``iters_per_chunk``
iterations, so the host is touched only between chunks (logging, evaluation,
checkpoints).

Before ``warmup_steps`` env steps have been taken no update is made and the
actions are uniform in [-1, 1] (``warmup_actions="uniform"``) or drawn from
the initial, untrained policy (``"policy"``, as the authors' code does); the
switch is a ``lax.cond`` on a counter shared by all seeds, so it is a real
branch, not a select.

``seeds = S`` runs S independent trainings in one program: every per-seed
leaf carries a leading axis of size S and the whole step is ``vmap``-ed over
it (seed ``s`` uses ``PRNGKey(seed + s)``, so ``seeds=2`` equals two
single-seed runs). The caller decides ``jit`` and sharding; :func:`shardings`
gives the data-parallel layout the driver uses: environment and replay rows
split over all local devices along the env axis, everything else replicated.
Replay sampling is stratified over env rows and vmapped over them, so each
device gathers from its own rows and the learner's batch is sharded on its
batch axis; XLA's SPMD partitioner turns the gradient sums into all-reduces.

:func:`compile_programs` is what a start does before its first update, as
fast as it can: traced programs are read back from the program store
(:mod:`dadac_jax.program_cache`) when a previous start left them, and the
init and chunk programs compile concurrently.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import os
import time
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

import envs as envs_lib
from dadac_jax import evaluation
from dadac_jax import learner as learner_lib
from dadac_jax import replay as replay_lib
from dadac_jax.errors import (CheckpointError, ConfigError, MemoryLimitError, NonFiniteError,
                              TrainingInterrupted)
from dadac_jax.config import INT32_MAX, WARMUP_ACTIONS, TrainConfig
from dadac_jax.stop_signals import StopSignals
from dadac_jax.types import Transition

__all__ = [
    "TrainConfig",
    "WARMUP_ACTIONS",
    "INT32_MAX",
    "TrainState",
    "make_train",
    "make_evaluate",
    "compile_programs",
    "Programs",
    "build",
    "shardings",
    "train",
]


class TrainState(NamedTuple):
    """The whole training state; per-seed leaves have a leading seed axis."""

    learner: Any        # LearnerState            [S, ...]
    replay: Any         # ReplayState             [S, N, T, ...]
    env: Any            # delayed env State       [S, N, ...]
    key: jax.Array      # PRNG keys               [S, 2]
    ep_return: jax.Array  # running agent return  [S, N]
    ep_length: jax.Array  # running length        [S, N]
    step: jax.Array     # env steps per seed taken so far (shared), int32 scalar
    updates: jax.Array  # gradient updates per seed so far (shared), int32 scalar


class ChunkMetrics(NamedTuple):
    """Per-seed statistics of one chunk (each leaf [S])."""

    episodes: jax.Array      # episodes finished in the chunk
    return_sum: jax.Array    # sum of their agent returns
    length_sum: jax.Array    # sum of their lengths
    learner: dict            # learner metrics averaged over the chunk's updates


class Components:
    """The env, learner and replay of a config (from :func:`build`).

    ``example_transition`` (one unbatched transition with the shapes and
    dtypes replay stores) is computed on first use: it traces the env.
    """

    def __init__(self, config: TrainConfig, env, learner, replay):
        self.config, self.env, self.learner, self.replay = config, env, learner, replay

    @functools.cached_property
    def example_transition(self) -> Transition:
        return example_transition(self.learner, self.env)


def build(config: TrainConfig, env=None, obs_size: Optional[int] = None) -> Components:
    """Builds the env, learner and replay a config describes.

    ``obs_size``: the env's observation size when the caller knows it (a
    stored program's record), so the env is not traced to find it.
    """
    env = env if env is not None else config.make_env()
    obs_size = env.observation_size if obs_size is None else int(obs_size)
    learner = learner_lib.make_learner(config.learner, obs_size, env.action_size,
                                       env.total_delay)
    have = getattr(env, "action_history", 0)
    if learner.action_history and have != learner.action_history:
        raise ValueError(f"{config.learner.algo} acts on the last {learner.action_history} actions "
                         f"sent but the env keeps {have} (envs.make(..., action_history="
                         f"{learner.action_history}))")
    if config.replay_per_env < learner.window:
        raise ConfigError(
            f"the replay holds {config.replay_per_env} transitions per env (replay_size "
            f"{config.replay_size}, capped at total_steps {config.total_steps}, over "
            f"{config.num_envs} envs), "
            f"fewer than the {learner.window} consecutive transitions of one {config.learner.algo} "
            f"sample window (total delay up to {env.total_delay.max_delay} steps): raise --steps "
            "or --replay-size, or lower --num-envs")
    replay = replay_lib.make_replay(config.replay_per_env, config.num_envs, learner.window)
    return Components(config, env, learner, replay)


def transition_from_step(learner, state, action, next_state) -> Transition:
    """The replay transition of one (batched) env step.

    ``obs`` is the delayed observation acted on, ``next_obs`` the one
    delivered after the step *before* any auto-reset. A learner's extra
    field ``X`` is read from ``state.info[X]`` (its value when acting), but
    ``next_X`` and the keys that describe the step itself
    (``envs.delay.STEP_INFO_KEYS``: ``env_reward``, ...) from
    ``next_state.info`` (pre-reset).
    """
    extras = {}
    for name in learner.replay_fields:
        after = name.startswith("next_") or name in envs_lib.STEP_INFO_KEYS
        src = next_state.info if after else state.info
        extras[name] = src[name]
    return Transition(obs=state.obs, action=action, reward=next_state.reward,
                      next_obs=next_state.info["next_obs"],
                      terminated=next_state.info["terminated"] > 0,
                      truncated=next_state.info["truncated"] > 0, extras=extras)


def example_transition(learner, env) -> Transition:
    """One unbatched transition with the shapes and dtypes replay stores."""
    def one(key):
        state = env.reset(key)
        nxt = env.step(state, jnp.zeros((env.action_size,), jnp.float32))
        return transition_from_step(learner, state, jnp.zeros((env.action_size,), jnp.float32), nxt)
    shapes = jax.eval_shape(one, jax.random.PRNGKey(0))
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


def _seed_keys(config: TrainConfig) -> jax.Array:
    return jnp.stack([jax.random.PRNGKey(config.seed + s) for s in range(config.seeds)])


def make_train(config: TrainConfig, env=None):
    """Returns ``(init, run_chunk)``, pure functions the caller may jit.

    ``init(keys=None) -> TrainState`` builds the state of all seeds (keys
    ``PRNGKey(config.seed + s)`` unless ``keys [S, 2]`` are given). ``run_chunk(state) -> (state, ChunkMetrics)`` advances
    every seed by ``config.steps_per_chunk`` env steps.
    """
    c = build(config, env)
    return _make_train(c)


def _make_train(c: Components):
    config, env, learner, replay = c.config, c.env, c.learner, c.replay
    n = config.num_envs
    env_repeats, updates_per_iter = config.iteration
    b = config.learner.batch_size
    groups = math.gcd(n, b)  # min(n, b) when one divides the other
    rows_per_group, samples_per_group = n // groups, b // groups
    action_size = env.action_size
    uniform_warmup = config.warmup_actions == "uniform"

    def init_one(key):
        k_learner, k_env, k_run = jax.random.split(key, 3)
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, n))
        return (learner.init(k_learner), replay.init(c.example_transition), env_state, k_run,
                jnp.zeros((n,), jnp.float32), jnp.zeros((n,), jnp.int32))

    def init(keys=None):
        keys = _seed_keys(config) if keys is None else keys
        parts = jax.vmap(init_one)(keys)
        return TrainState(*parts, step=jnp.int32(0), updates=jnp.int32(0))

    def sample(replay_state, key):
        """Stratified over env rows: ``groups`` groups of rows, vmapped."""
        grouped = jax.tree.map(lambda x: x.reshape((groups, rows_per_group) + x.shape[1:]), replay_state)
        keys = jax.random.split(key, groups)
        batch = jax.vmap(lambda s, k: replay.sample(s, k, samples_per_group))(grouped, keys)
        return jax.tree.map(lambda x: x.reshape((b,) + x.shape[2:]), batch)

    def env_step(carry, key, params, learning):
        env_state, replay_state, ep_return, ep_length, stats = carry
        k_act, k_rand = jax.random.split(key)
        obs = jax.vmap(learner.policy_input)(env_state.obs, env_state.info)
        policy_action = learner.act(params, obs, k_act)
        if uniform_warmup:
            random_action = jax.random.uniform(k_rand, (n, action_size), jnp.float32, -1.0, 1.0)
            action = jnp.where(learning, policy_action, random_action)
        else:  # the (initial) policy acts in warm-up too: no update changed it yet
            action = policy_action
        next_state = jax.vmap(env.step)(env_state, action)
        transition = transition_from_step(learner, env_state, action, next_state)
        replay_state = replay.add(replay_state, transition)
        done = next_state.done > 0
        ep_return = ep_return + next_state.reward
        ep_length = ep_length + 1
        episodes, return_sum, length_sum = stats
        stats = (episodes + jnp.sum(done),
                 return_sum + jnp.sum(jnp.where(done, ep_return, 0.0)),
                 length_sum + jnp.sum(jnp.where(done, ep_length, 0)))
        ep_return = jnp.where(done, 0.0, ep_return)
        ep_length = jnp.where(done, 0, ep_length)
        return (next_state, replay_state, ep_return, ep_length, stats)

    policy_delay = config.learner.policy_delay

    def do_updates(learner_state, replay_state, key, updates):
        """``updates_per_iter`` updates; ``updates`` (shared by all seeds, so
        unbatched under the seeds vmap) schedules the policy half, keeping
        its ``lax.cond`` a real branch (equal to ``learner_state.step``)."""
        def one(ls, xs):
            k, i = xs
            k_sample, k_update = jax.random.split(k)
            do_policy = (updates + i) % policy_delay == policy_delay - 1
            ls, metrics = learner.update(ls, sample(replay_state, k_sample), k_update, do_policy)
            return ls, metrics
        xs = (jax.random.split(key, updates_per_iter), jnp.arange(updates_per_iter, dtype=jnp.int32))
        ls, metrics = jax.lax.scan(one, learner_state, xs)
        return ls, jax.tree.map(lambda m: jnp.mean(m, axis=0), metrics)

    # Behind jit so its trace is cached: the metric-shape queries below and
    # the step itself trace the learner once (inlined in the chunk program).
    do_updates = jax.jit(do_updates)

    def iteration_one(seed_state, learning, updates):
        learner_state, replay_state, env_state, key, ep_return, ep_length, stats, msum = seed_state
        key, k_env, k_upd = jax.random.split(key, 3)
        carry = (env_state, replay_state, ep_return, ep_length, stats)
        params = learner.acting_params(learner_state)
        carry, _ = jax.lax.scan(lambda cr, k: (env_step(cr, k, params, learning), None),
                                carry, jax.random.split(k_env, env_repeats))
        env_state, replay_state, ep_return, ep_length, stats = carry
        metrics_shape = jax.eval_shape(do_updates, learner_state, replay_state, k_upd, updates)[1]
        learner_state, metrics = jax.lax.cond(
            learning,
            lambda: do_updates(learner_state, replay_state, k_upd, updates),
            lambda: (learner_state, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), metrics_shape)))
        msum = jax.tree.map(lambda a, m: a + jnp.where(learning, m, 0.0), msum, metrics)
        return (learner_state, replay_state, env_state, key, ep_return, ep_length, stats, msum)

    def run_chunk(state: TrainState):
        s = config.seeds
        stats0 = (jnp.zeros((s,), jnp.int32), jnp.zeros((s,), jnp.float32), jnp.zeros((s,), jnp.int32))
        one_ls = jax.tree.map(lambda x: x[0], state.learner)
        one_rs = jax.tree.map(lambda x: x[0], state.replay)
        mshape = jax.eval_shape(do_updates, one_ls, one_rs, jax.random.PRNGKey(0), state.updates)[1]
        msum0 = jax.tree.map(lambda m: jnp.zeros((s,) + m.shape, jnp.float32), mshape)
        per_seed = (state.learner, state.replay, state.env, state.key, state.ep_return,
                    state.ep_length, stats0, msum0)

        def body(carry, _):
            per_seed, step, updates = carry
            learning = step >= config.warmup_steps
            per_seed = jax.vmap(iteration_one, in_axes=(0, None, None))(per_seed, learning, updates)
            step = step + config.steps_per_iter
            updates = updates + jnp.where(learning, updates_per_iter, 0)
            return (per_seed, step, updates), learning

        (per_seed, step, updates), learned = jax.lax.scan(
            body, (per_seed, state.step, state.updates), None, length=config.iters_per_chunk)
        learner_state, replay_state, env_state, key, ep_return, ep_length, stats, msum = per_seed
        n_learn = jnp.maximum(jnp.sum(learned), 1)
        metrics = ChunkMetrics(episodes=stats[0], return_sum=stats[1], length_sum=stats[2],
                               learner=jax.tree.map(lambda m: m / n_learn, msum))
        new_state = TrainState(learner_state, replay_state, env_state, key, ep_return, ep_length,
                               step, updates)
        return new_state, metrics

    return init, run_chunk


def make_evaluate(config: TrainConfig, env=None, learner=None):
    """Returns ``evaluate(learner_states, key) -> returns [S, eval_episodes]``.

    Deterministic policy, ``eval_episodes`` delayed envs per seed, each run
    to its agent-side episode end (:func:`dadac_jax.evaluation.run_episodes`;
    seed ``i`` uses ``split(key, seeds)[i]``). Pure; the caller jits it.
    """
    if env is None or learner is None:
        c = build(config, env)
        env, learner = c.env, c.learner
    act = functools.partial(evaluation.act_on_state, learner, deterministic=True)

    def one_seed(learner_state, key):
        return evaluation.run_episodes(env, act, learner.acting_params(learner_state), key,
                                       config.eval_episodes)

    def evaluate(learner_states, key):
        keys = jax.random.split(key, config.seeds)
        return jax.vmap(one_seed)(learner_states, keys)

    return evaluate


def make_mesh(config: TrainConfig, devices=None) -> jax.sharding.Mesh:
    """A 1-D mesh over the devices for data parallelism.

    The axis is ``"env"`` (env and replay rows split over devices) when
    ``num_envs`` divides over them, else ``"seed"`` (whole seeds per device)
    when ``seeds`` does; it uses the largest device count that divides.
    Default devices: ``jax.devices()`` (all hosts' under ``jax.distributed``).
    """
    devices = list(devices if devices is not None else jax.devices())
    for d in range(len(devices), 0, -1):
        for axis, count in (("env", config.num_envs), ("seed", config.seeds)):
            if count % d == 0:
                return jax.sharding.Mesh(np.array(devices[:d]), (axis,))


def shardings(state_shape: TrainState, mesh: jax.sharding.Mesh) -> TrainState:
    """The data-parallel layout of a :class:`TrainState` on ``mesh``.

    On an ``"env"`` mesh, env and replay rows (their axis 1, after the seed
    axis) are split over devices and the learner replicated: each device
    steps its envs and gathers its samples (sampling is stratified over
    rows) and XLA all-reduces the gradients. On a ``"seed"`` mesh every
    per-seed leaf is split on its seed axis (axis 0). Counters replicated.
    """
    P = jax.sharding.PartitionSpec
    rep = jax.sharding.NamedSharding(mesh, P())
    # Zero-size leaves (an MJX model's empty fields, an empty action history)
    # stay replicated: XLA hands them back unsharded whatever was asked.
    if mesh.axis_names == ("seed",):
        seeds = jax.sharding.NamedSharding(mesh, P("seed"))
        split = lambda tree: jax.tree.map(lambda x: seeds if x.size else rep, tree)  # noqa: E731
        return TrainState(learner=split(state_shape.learner), replay=split(state_shape.replay),
                          env=split(state_shape.env), key=seeds, ep_return=seeds,
                          ep_length=seeds, step=rep, updates=rep)
    rows = jax.sharding.NamedSharding(mesh, P(None, "env"))
    per_row = lambda tree: jax.tree.map(lambda x: rows if x.ndim >= 2 and x.size else rep, tree)  # noqa: E731
    rep_tree = lambda tree: jax.tree.map(lambda _: rep, tree)  # noqa: E731
    return TrainState(
        learner=rep_tree(state_shape.learner), replay=per_row(state_shape.replay),
        env=per_row(state_shape.env), key=rep, ep_return=rows, ep_length=rows,
        step=rep, updates=rep)


def _nbytes(tree) -> int:
    return sum(math.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def _bytes_per_transition(config: TrainConfig, state_shape: TrainState) -> int:
    return _nbytes(state_shape.replay.data) // (config.seeds * config.num_envs * config.replay_per_env)


def memory_estimate(c: Components, state_shape: TrainState) -> dict:
    """Bytes of every allocation that grows with the config, by what it is.

    ``state_shape`` is the training state's pytree of shapes (from
    ``jax.eval_shape`` or a stored program: nothing is allocated). Two
    states are alive at once (the trainer keeps the last completed chunk's
    while the next runs); beside them the learner's sampled ``[B, W]``
    windows and the evaluation envs of every seed.
    """
    config = c.config
    s, n = config.seeds, config.num_envs
    per_env = _nbytes(state_shape.env) // (s * n)
    return {
        "training state x2 (replay, env delay queues, learner)": 2 * _nbytes(state_shape),
        "sampled windows": s * config.learner.batch_size * c.learner.window
        * _bytes_per_transition(config, state_shape),
        "evaluation envs": s * config.eval_episodes * per_env if config.eval_every else 0,
    }


def total_memory_bytes() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return 0


def check_memory(c: Components, state_shape: TrainState, fraction: float = 0.7) -> None:
    """Refuses, with the figures, a run whose arrays cannot fit in memory.

    The budget is ``fraction`` of physical memory (the rest is for XLA's
    temporaries, the program and a checkpoint's host copy). Raises
    :class:`~dadac_jax.errors.MemoryLimitError`.
    """
    parts = memory_estimate(c, state_shape)
    need, have = sum(parts.values()), total_memory_bytes()
    if have and need > fraction * have:
        config = c.config
        detail = ", ".join(f"{k} {v / 2**30:.2f} GiB" for k, v in parts.items())
        raise MemoryLimitError(
            f"this run needs {need / 2**30:.1f} GiB ({detail}; replay "
            f"{_bytes_per_transition(config, state_shape)} B/transition "
            f"x {config.replay_per_env} x {config.num_envs} envs x {config.seeds} seeds) but this "
            f"machine has {have / 2**30:.1f} GiB ({fraction:.0%} usable): lower --replay-size, "
            "--seeds, --num-envs or --steps")


class Programs(NamedTuple):
    """A config's compiled programs (from :func:`compile_programs`).

    ``init() -> TrainState`` and ``run_chunk(state) -> (state, ChunkMetrics)``
    (its input not donated: the caller may keep it) are compiled; ``evaluate(learner_states, key)`` is
    jitted and compiles at its first call. ``state_shape`` is the state's
    pytree of ``jax.ShapeDtypeStruct`` with its shardings. ``stored`` says whether the traced programs came
    from the program store (no tracing this start).
    """

    components: Components
    mesh: jax.sharding.Mesh
    state_shape: TrainState
    init: Callable
    run_chunk: Callable
    evaluate: Callable
    stored: bool


def compile_programs(config: TrainConfig, env=None, devices=None, store_dir="default") -> Programs:
    """Builds, traces and compiles everything a training run needs before its
    first update, as fast as a start can.

    * On one device, and unless ``env`` is an object (not described by the
      config), the traced programs live in a :class:`~dadac_jax.program_cache.ProgramStore`
      (``store_dir``; ``"default"``: :func:`dadac_jax.compile_cache.program_dir`,
      None while the compilation cache is off): a warm start reads them back
      instead of tracing (with the env's observation size recorded beside
      them), and their compiles are compilation-cache hits. What is read back
      is checked against the rest: the record's observation size against the
      stored ``init``'s states, ``run_chunk``'s argument and result state
      against ``init``'s result, ``evaluate``'s arguments against
      ``(state.learner, key)``. An entry that is unreadable, fails those
      checks or fails to compile is traced again and overwritten, with a
      warning (as is a record that is not what it should be).
    * ``init`` and ``run_chunk`` compile concurrently (XLA compiles outside
      the GIL), so a cold start waits for the longer compile, not the sum.
    """
    import warnings

    from dadac_jax import compile_cache, program_cache

    mesh = make_mesh(config, devices)
    if store_dir == "default":
        store_dir = compile_cache.program_dir()
    store = None
    if store_dir is not None and env is None and mesh.size == 1:
        store = program_cache.ProgramStore(store_dir, config.to_dict(), list(mesh.devices.flat))

    def obs_mismatch(init_fn, obs_size):  # why init's states do not hold obs_size observations
        try:
            width = init_fn.out_shape.env.obs.shape[-1]
        except Exception:
            width = None
        return None if width == obs_size else f"init's observations: {width} wide, not {obs_size}"

    meta = store.meta({"obs_size": (1, 1 << 20)}) if store is not None else None
    if meta is not None:  # trusted only where the stored init agrees with it
        stored_init = store.load("init")
        why = "no init" if stored_init is None else obs_mismatch(stored_init, meta["obs_size"])
        if why is not None:
            if stored_init is not None:
                warnings.warn(f"program store file {store.path / 'meta.json'} disagrees with the "
                              f"stored init ({why}); rebuilding it")
            meta = None
    c = build(config, env, obs_size=meta["obs_size"] if meta else None)
    init, run_chunk = _make_train(c)
    evaluate = make_evaluate(config, c.env, c.learner)

    if store is None:
        init_fn, run_fn = init, run_chunk
        state_shape = jax.eval_shape(init)
        eval_j = jax.jit(evaluate)
    else:
        def stored_programs(rebuild=False):  # init and run_chunk, read back where they check out
            init_fn = store.function("init", init, lambda: (), rebuild=rebuild,
                                     check=lambda f: obs_mismatch(f, c.learner.obs_size))
            state = init_fn.out_shape
            run_fn = store.function(
                "run_chunk", run_chunk, lambda: (state,), rebuild=rebuild,
                check=lambda f: None if program_cache.same_shapes(f.out_shape[0], state)
                else "its result's state differs from its argument")
            return init_fn, run_fn

        init_fn, run_fn = stored_programs()
        state_shape = init_fn.out_shape
        learner_shape = state_shape.learner
        key_shape = jax.ShapeDtypeStruct((2,), jnp.uint32)

        @functools.lru_cache(maxsize=None)
        def stored_evaluate():  # traced (or read back) at the first evaluation
            shapes = lambda: (learner_shape, key_shape)  # noqa: E731
            fn = store.function("evaluate", evaluate, shapes)
            if fn.from_store:
                try:  # a program that cannot run here fails to lower
                    jax.jit(fn).lower(*shapes())
                except Exception as e:
                    warnings.warn(f"program store entry {store.files('evaluate')[0]} failed to "
                                  f"lower ({e!r}); tracing it again")
                    fn = store.function("evaluate", evaluate, shapes, rebuild=True)
            return jax.jit(fn)

        eval_j = lambda learner_states, key: stored_evaluate()(learner_states, key)  # noqa: E731
        if meta is None:
            store.save_meta({"obs_size": c.learner.obs_size})
    check_memory(c, state_shape)  # shapes only: nothing allocated or compiled yet

    def compile_both(init_fn, run_fn, state_shape):  # -> init, run_chunk, sharded state shapes
        sh = shardings(state_shape, mesh)
        init_j = jax.jit(init_fn, out_shardings=sh)
        # Not donated: the trainer keeps the last completed state while the next chunk runs.
        run_j = jax.jit(run_fn, in_shardings=(sh,))
        state_shape = jax.tree.map(lambda s, d: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=d),
                                   state_shape, sh)
        # Lowering is Python (serial); the two compiles then overlap.
        lowered = (init_j.lower(), run_j.lower(state_shape))
        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            init_c, run_c = pool.map(lambda low: low.compile(), lowered)
        return init_c, run_c, state_shape

    try:
        init_c, run_c, state_shape = compile_both(init_fn, run_fn, state_shape)
    except Exception as e:
        if store is None or not (init_fn.from_store or run_fn.from_store):
            raise
        warnings.warn(f"program store entries {store.files('init')[0]} and "
                      f"{store.files('run_chunk')[0]} failed to compile ({e!r}); "
                      "tracing them again")
        init_fn, run_fn = stored_programs(rebuild=True)
        init_c, run_c, state_shape = compile_both(init_fn, run_fn, init_fn.out_shape)
    stored = store is not None and meta is not None and init_fn.from_store and run_fn.from_store
    return Programs(c, mesh, state_shape, init_c, run_c, eval_j, stored=stored)


def train(env, config: Optional[TrainConfig] = None, *, out: Optional[str] = None,
          resume: bool = False, overwrite: bool = False, progress: bool = True, devices=None,
          log_fn=None, handle_signals: bool = True):
    """Trains and returns ``(make_policy, params, metrics)``.

    Args:
      env: a registered env name, or an env object (the delayed env from
        ``envs.make``); a name overrides ``config.env``.
      config: a :class:`TrainConfig` (defaults: the paper's).
      out: run directory for config, metrics, curve and checkpoints; None
        keeps everything in memory (no checkpoints). One run per directory:
        it is locked while training (:mod:`dadac_jax.run_dir`), and a fresh
        run into a directory that holds a run is refused unless ``overwrite``.
      resume: continue from the newest intact checkpoint in ``out``.
      overwrite: delete the run in ``out`` first and start again.
      progress: show a progress bar (env steps, steps/s, last eval, ETA).
      devices: devices to shard envs and replay over (default: all local).
      handle_signals: SIGINT and SIGTERM stop the run after saving the last
        completed chunk (from the main thread only; see
        :mod:`dadac_jax.stop_signals`).

    Checkpoints are written every ``config.checkpoint_every`` env steps, at
    the end and on SIGINT / SIGTERM. The state of the chunk in flight is never
    waited for nor saved: the trainer keeps the last completed chunk's state
    (the chunk program does not donate its input, so two states are alive).

    Raises:
      ConfigError (and its kinds, from :mod:`dadac_jax.errors`): before
        anything is compiled: a bad config, a run directory in use or holding
        another run, no intact checkpoint, a checkpoint of another config, a
        run that cannot fit in memory.
      TrainingInterrupted: after SIGINT / SIGTERM, once the checkpoint is written.
      NonFiniteError: a seed's losses or parameters became NaN or infinite;
        the newest (finite) checkpoint is kept.

    Returns:
      make_policy: ``make_policy(params, deterministic=True) -> f(obs, key=None,
        info=None)`` for one seed's params (index the seed axis of
        ``params``): the action for the delayed env state's ``obs``; the
        baselines also read its ``info`` (the last actions sent), so pass
        ``info=state.info`` there.
      params: the acting (actor) params of every seed, leading axis = seed.
      metrics: the list of logged rows (train and eval).
    """
    from dadac_jax import run_dir as run_dir_lib

    config = config or TrainConfig()
    env_obj = None
    if isinstance(env, str):
        if env != config.env:
            config = dataclasses.replace(config, env=env)
    elif env is not None:
        env_obj = env
    if resume and not out:
        raise ConfigError("resume needs a run directory (out)")
    run = run_dir_lib.open_run_dir(out, resume=resume, overwrite=overwrite) if out else None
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
            if learner.action_history and (info is None or "action_history" not in info):
                raise ValueError(f"{config.learner.algo} acts on the observation and the last "
                                 f"{learner.action_history} actions sent: pass info=state.info")
            key = jax.random.PRNGKey(0) if key is None else key
            return learner.act(params, learner.policy_input(obs, info or {}), key,
                               deterministic=deterministic)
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


def _wait_ready(tree, stop: StopSignals) -> bool:
    """Waits for every array of ``tree``; False (without waiting further) as
    soon as a stop signal has arrived."""
    leaves = jax.tree.leaves(tree)
    pause = 0.001
    while not all(x.is_ready() for x in leaves):
        if stop.signum is not None:
            return False
        time.sleep(pause)
        pause = min(2 * pause, 0.05)
    return True


def _train_loop(config: TrainConfig, env_obj, out, resume, progress, devices, log_fn,
                handle_signals):
    """The host side of :func:`train` once its run directory is held."""
    from dadac_jax import checkpoint as ckpt_lib
    from dadac_jax.progress import Progress, Throughput
    from dadac_jax.run_log import RunLog

    config_dict = config.to_dict()
    ckpt_dir = os.path.join(out, "checkpoints") if out else None
    start_step = None
    if resume:  # checked before anything compiles: a wrong directory fails at once
        start_step, record = ckpt_lib.newest_intact(ckpt_dir)
        if config.total_steps < start_step:
            raise ConfigError(f"the run in {out} is already at step {start_step}: --steps "
                              f"{config.total_steps} is below it (give more steps to train longer)")
        ckpt_lib.check_compatible(record["config"], config_dict, path=f"{ckpt_dir}/step_{start_step}")

    progs = compile_programs(config, env_obj, devices)
    c, run_j, eval_j = progs.components, progs.run_chunk, progs.evaluate
    if resume:
        try:
            state = TrainState(*ckpt_lib.restore(ckpt_dir, start_step, progs.state_shape))
        except Exception as e:  # verified bytes that are not this run's state
            raise CheckpointError(f"checkpoint {ckpt_dir}/step_{start_step} is intact but does not "
                                  f"restore into this run's state: {e}") from e
    else:
        state = progs.init()

    log = RunLog(out, config_dict, resume_step=start_step, title=config.env,
                 label=_label(config)) if out else None
    rows: list[dict] = list(log.rows) if log else []
    saved_step = start_step

    def emit(row):
        rows.append(row)
        if log:
            log.log(row)
        if log_fn:
            log_fn(row)

    throughput = Throughput(config.warmup_steps, config.total_steps)

    def save(completed):
        nonlocal saved_step
        if ckpt_dir:
            t0 = time.perf_counter()
            ckpt_lib.save(ckpt_dir, int(completed.step), completed, {"config": config_dict})
            saved_step = int(completed.step)
            throughput.add_host("checkpoint", time.perf_counter() - t0)

    def evaluate(step):
        t0 = time.perf_counter()
        key = evaluation.evaluation_key(config.seed, step)
        returns = np.asarray(jax.device_get(eval_j(state.learner, key)))  # [S, E]
        per_seed = returns.mean(axis=1)
        emit({"kind": "eval", "step": step, "return_mean": float(per_seed.mean()),
              "return_std": float(per_seed.std()), "returns": per_seed.tolist()})
        throughput.add_host("eval", time.perf_counter() - t0)
        return float(per_seed.mean())

    def host_remaining(step):  # evaluations and checkpoints still to come after ``step``
        def count(every):
            if step >= config.total_steps:
                return 0
            if not every:
                return 1
            return config.total_steps // every - step // every + (config.total_steps % every != 0)
        return {"eval": count(config.eval_every) if config.eval_every else 0,
                "checkpoint": count(config.checkpoint_every) if ckpt_dir else 0}

    finite_groups = jax.jit(_finite_groups)
    step = int(state.step)
    last_eval = next((r["return_mean"] for r in reversed(rows) if r["kind"] == "eval"), None)
    seeds_note = f" ({config.seeds} seeds)" if config.seeds > 1 else ""
    bar = Progress(config.total_steps, initial=step, enabled=progress,
                   desc=f"{config.learner.algo} {config.env}{seeds_note}")
    with StopSignals(handle_signals) as stop:
        try:
            if config.eval_every and step == 0 and not any(
                    r["kind"] == "eval" and r["step"] == 0 for r in rows):
                last_eval = evaluate(0)  # the untrained policy: where the curve starts
            while step < config.total_steps and stop.signum is None:
                t0 = time.perf_counter()
                pending, m = run_j(state)  # ``state``, the last completed chunk, stays valid
                if not _wait_ready((pending.step, m), stop):
                    break
                m = jax.device_get(m)
                dt = time.perf_counter() - t0
                new_step = int(pending.step)
                which = throughput.add_chunk(step, new_step, dt)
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
                emit(row)
                bad = _first_nonfinite(losses, jax.device_get(finite_groups(pending.learner)))
                if bad is not None:
                    seed, quantity = bad
                    kept = (f"the newest checkpoint, step {saved_step} in {ckpt_dir}, holds finite "
                            "values" if saved_step is not None else "no checkpoint had been written")
                    raise NonFiniteError(
                        f"non-finite {quantity} in seed {seed} (PRNG seed {config.seed + seed}) "
                        f"after step {new_step}: training stopped; {kept}",
                        seed=seed, step=new_step, quantity=quantity, checkpoint_step=saved_step)
                state, prev_step, step = pending, step, new_step
                crossed = lambda every: every and (step // every > prev_step // every)  # noqa: E731
                if config.eval_every and (crossed(config.eval_every) or step >= config.total_steps):
                    last_eval = evaluate(step)
                if crossed(config.checkpoint_every) or step >= config.total_steps:
                    save(state)
                now = "learning" if step >= config.warmup_steps else "warmup"
                bar.update(step, which=now if config.warmup_steps else "",
                           steps_per_s=throughput.rate(now) or (config.steps_per_chunk / dt),
                           last_eval=last_eval, eta=throughput.eta(step, host_remaining(step)))
            if stop.signum is not None and step < config.total_steps:
                bar.close()
                if ckpt_dir and saved_step != step:
                    save(state)
                message = (f"interrupted: checkpoint saved at step {step} in {out}; continue with "
                           f"--resume {out}" if ckpt_dir else
                           f"interrupted at step {step}: no run directory, nothing saved")
                raise TrainingInterrupted(message, signum=stop.signum,
                                          step=step if ckpt_dir else None, run_dir=out)
        finally:
            bar.close()
            if log:
                log.close()
    return state, c, rows


def _label(config: TrainConfig) -> str:
    """``dadac, obs delay gamma`` (``, action delay ...`` when there is one)."""
    label = f"{config.learner.algo}, obs delay {config.delays.obs.name}"
    if config.action_delay is not None:
        label += f", action delay {config.delays.action.name}"
    return label
