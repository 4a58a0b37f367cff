"""The training programs, pure: ``init`` and ``run_chunk`` of a config, and
its evaluation.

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
single-seed runs). Replay sampling is stratified over env rows and vmapped
over them, so with the rows split over devices (:mod:`dadac_jax.training.layout`)
each device gathers from its own rows.

Nothing here is jitted, sharded or run: the caller decides
(:mod:`dadac_jax.training.compiling` compiles them, :mod:`dadac_jax.training.trainer` runs them).
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp

from dadac_jax.agent import delay_estimation
from dadac_jax.core import env_info
from dadac_jax.training import evaluation
from dadac_jax.agent import learner as learner_lib
from dadac_jax.agent import replay as replay_lib
from dadac_jax.config import TrainConfig
from dadac_jax.core.errors import ConfigError, option
from dadac_jax.core.types import Transition

__all__ = ["TrainState", "SeedState", "ChunkMetrics", "Components", "build", "make_train", "make_train_from",
           "make_evaluate", "transition_from_step", "example_transition"]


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
    # the measured delays (delay_estimation.ChannelEstimates [S, K + 1]) when
    # the learner's delay is estimated, else None (no leaves)
    delay_estimate: Any = None


class SeedState(NamedTuple):
    """One seed's part of a chunk's carry (the per-seed leaves of
    :class:`TrainState`, plus the chunk's running statistics)."""

    learner: Any
    replay: Any
    env: Any
    key: jax.Array
    ep_return: jax.Array
    ep_length: jax.Array
    stats: tuple          # (episodes finished, their return sum, their length sum)
    metric_sum: dict      # learner metrics summed over the chunk's learning iterations
    delay_estimate: Any = None


class ChunkMetrics(NamedTuple):
    """Per-seed statistics of one chunk (each leaf [S])."""

    episodes: jax.Array      # episodes finished in the chunk
    return_sum: jax.Array    # sum of their agent returns
    length_sum: jax.Array    # sum of their lengths
    learner: dict            # learner metrics averaged over the chunk's updates
    delay_pmf: Any = None    # the estimated total-delay PMF at the chunk's end [S, K + 1]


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
    told = config.learner_delay() if config.assumed_delay is not None else env.total_delay
    learner = learner_lib.make_learner(config.learner, obs_size, env.action_size, told)
    if learner.packet_ages and not getattr(env, "packet_ages", False):
        raise ValueError(f"{config.learner.algo} reads each packet's ages, but the env does not "
                         "report them (envs.make(..., packet_ages=True))")
    have = getattr(env, "action_history", 0)
    if learner.action_history and have != learner.action_history:
        raise ValueError(f"{config.learner.algo} acts on the last {learner.action_history} actions "
                         f"sent but the env keeps {have} (envs.make(..., action_history="
                         f"{learner.action_history}))")
    segment_length = config.learner.segment_length
    span = learner.window + segment_length - 1
    if config.replay_per_env < span:
        what = (f"the {learner.window} consecutive transitions of one {config.learner.algo} "
                f"sample window" if segment_length == 1 else
                f"the {span} consecutive transitions of one segment of {segment_length} "
                f"{config.learner.algo} windows of {learner.window}")
        lower = f"lower {option('num_envs')}" + (
            f" or {option('segment_length')}" if segment_length > 1 else "")
        raise ConfigError(
            f"the replay holds {config.replay_per_env} transitions per env (replay_size "
            f"{config.replay_size}, capped at total_steps {config.total_steps}, over "
            f"{config.num_envs} envs), fewer than {what} (total delay up to "
            f"{env.total_delay.max_delay} steps): raise "
            f"{option('total_steps')} or {option('replay_size')}, or {lower}")
    replay = replay_lib.make_replay(config.replay_per_env, config.num_envs, learner.window)
    return Components(config, env, learner, replay)


def transition_from_step(learner, state, action, next_state) -> Transition:
    """The replay transition of one (batched) env step.

    ``obs`` is the delayed observation acted on, ``next_obs`` the one
    delivered after the step *before* any auto-reset. A learner's extra
    field is read from ``state.info`` (its value when acting) when it
    describes the state, from ``next_state.info`` (pre-reset) when it
    describes the step (:mod:`dadac_jax.core.env_info`: ``env_reward``,
    ``next_true_obs``, ...).
    """
    extras = {}
    for name in learner.replay_fields:
        src = next_state.info if env_info.describes_step(name) else state.info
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
    return make_train_from(build(config, env))


class ChunkPlan(NamedTuple):
    """The static sizes of a config's chunk program (from :func:`chunk_plan`)."""

    c: Components
    n: int                  # envs per seed
    env_repeats: int        # vectorised env steps per iteration
    updates_per_iter: int   # gradient updates per learning iteration
    draws: int              # samples (windows, or segments of windows) per update
    groups: int             # replay sampling strata of env rows
    rows_per_group: int
    samples_per_group: int
    forgetting: float       # the estimator's forgetting per vector step


def chunk_plan(c: Components) -> ChunkPlan:
    """The sizes :func:`make_train_from`'s programs are built with."""
    config = c.config
    n = config.num_envs
    env_repeats, updates_per_iter = config.iteration
    draws = config.learner.batch_size // config.learner.segment_length
    groups = math.gcd(n, draws)  # min(n, draws) when one divides the other
    # the estimator forgets once per vector step: F per env step, n env steps
    forgetting = config.delay_forgetting ** n
    return ChunkPlan(c, n, env_repeats, updates_per_iter, draws, groups, n // groups,
                     draws // groups, forgetting)


def init_state(p: ChunkPlan, keys=None, env_state=None) -> TrainState:
    """The state of all seeds (keys ``PRNGKey(config.seed + s)`` unless
    ``keys [S, 2]`` are given). The envs' state is ``env_state`` when given
    (``[S, n, ...]``: a host run's first view of its envs), else each seed's
    ``n`` compiled envs reset with its env key."""
    c, config = p.c, p.c.config

    def init_one(key):
        k_learner, k_env, k_run = jax.random.split(key, 3)
        return c.learner.init(k_learner), c.replay.init(c.example_transition), k_env, k_run

    keys = _seed_keys(config) if keys is None else keys
    learner_state, replay_state, env_keys, run_keys = jax.vmap(init_one)(keys)
    if env_state is None:
        env_state = jax.vmap(lambda k: jax.vmap(c.env.reset)(jax.random.split(k, p.n)))(env_keys)
    estimate = None
    if config.learner.estimated_delay:
        estimate = jax.vmap(lambda _: delay_estimation.init_channels(
            config.learner.max_delay, config.delay_prior))(keys)
    shape = (keys.shape[0], p.n)
    return TrainState(learner_state, replay_state, env_state, run_keys,
                      jnp.zeros(shape, jnp.float32), jnp.zeros(shape, jnp.int32),
                      step=jnp.int32(0), updates=jnp.int32(0), delay_estimate=estimate)


def channel_counts(info: dict, max_delay: int) -> tuple:
    """``(obs, action)``: a step's arrivals by delay, with the packets found
    lost past the estimator's window (:func:`delay_estimation.with_lost`)."""
    return tuple(delay_estimation.with_lost(info[f"{ch}_arrivals"], info.get(f"{ch}_lost"),
                                            max_delay) for ch in ("obs", "action"))


def measure_delays(p: ChunkPlan, estimate, learner_state, arrivals):
    """``(estimate, learner_state)`` after an iteration's vector steps
    (``arrivals``: ``(obs, action)`` counts ``[env_repeats, n, K + 1]``,
    summed over envs): the estimator updated, and the learner's target PMF
    set to the total delay it now estimates."""
    def one(est, arr):
        return delay_estimation.update_channels(est, *(jnp.sum(a, axis=0) for a in arr),
                                                p.forgetting), None
    estimate = jax.lax.scan(one, estimate, arrivals)[0]
    return estimate, learner_state._replace(
        pmf=delay_estimation.total_pmf(estimate.obs, estimate.action))


def estimated_pmfs(estimate):
    """Every seed's estimated total-delay PMF ``[S, K + 1]`` (None without an estimate)."""
    if estimate is None:
        return None
    return jax.vmap(delay_estimation.total_pmf)(estimate.obs, estimate.action)


def sample_batch(p: ChunkPlan, replay_state, key):
    """One update's batch, stratified over env rows: ``groups`` groups of
    rows, vmapped."""
    replay, segment_length = p.c.replay, p.c.config.learner.segment_length
    if segment_length == 1:
        sample_group = lambda s, k: replay.sample(s, k, p.samples_per_group)  # noqa: E731
    else:
        sample_group = lambda s, k: replay.sample_segments(  # noqa: E731
            s, k, p.samples_per_group, segment_length)
    grouped = jax.tree.map(lambda x: x.reshape((p.groups, p.rows_per_group) + x.shape[1:]),
                           replay_state)
    keys = jax.random.split(key, p.groups)
    batch = jax.vmap(sample_group)(grouped, keys)
    return jax.tree.map(lambda x: x.reshape((p.draws,) + x.shape[2:]), batch)


def env_step(p: ChunkPlan, carry, key, params, learning):
    """One vectorised step of a seed's ``n`` envs, into replay: the policy
    acts (in warm-up, ``learning`` False, uniform actions unless
    ``warmup_actions="policy"``); finished episodes add to the statistics.
    Returns the carry and, with an estimated delay, the step's arrival counts."""
    env, learner, replay = p.c.env, p.c.learner, p.c.replay
    env_state, replay_state, ep_return, ep_length, stats = carry
    k_act, k_rand = jax.random.split(key)
    obs = jax.vmap(learner.policy_input)(env_state.obs, env_state.info)
    policy_action = learner.act(params, obs, k_act)
    if p.c.config.warmup_actions == "uniform":
        random_action = jax.random.uniform(k_rand, (p.n, env.action_size), jnp.float32, -1.0, 1.0)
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
    arrivals = (channel_counts(next_state.info, p.c.config.learner.max_delay)
                if p.c.config.learner.estimated_delay else None)
    return (next_state, replay_state, ep_return, ep_length, stats), arrivals


def update_steps(p: ChunkPlan, learner_state, replay_state, key, updates):
    """``updates_per_iter`` updates; ``updates`` (shared by all seeds, so
    unbatched under the seeds vmap) schedules the policy half, keeping its
    ``lax.cond`` a real branch (equal to ``learner_state.step``; with
    ``policy_delay`` 1 every update runs it, no branch). Returns
    the learner state and its metrics averaged over the updates."""
    learner, policy_delay = p.c.learner, p.c.config.learner.policy_delay

    def one(ls, xs):
        k, i = xs
        k_sample, k_update = jax.random.split(k)
        do_policy = (True if policy_delay == 1
                     else (updates + i) % policy_delay == policy_delay - 1)
        ls, metrics = learner.update(ls, sample_batch(p, replay_state, k_sample), k_update,
                                     do_policy)
        return ls, metrics
    xs = (jax.random.split(key, p.updates_per_iter),
          jnp.arange(p.updates_per_iter, dtype=jnp.int32))
    ls, metrics = jax.lax.scan(one, learner_state, xs)
    return ls, jax.tree.map(lambda m: jnp.mean(m, axis=0), metrics)


def updates_when(do_updates, learning, learner_state, replay_state, key, updates, metric_sum):
    """``do_updates(learner_state, replay_state, key, updates)`` when ``learning``
    (a real branch, ``lax.cond``), else the state as it is; its metrics added
    to ``metric_sum`` (nothing while not learning). Returns the learner
    state and the sum."""
    metrics_shape = jax.eval_shape(do_updates, learner_state, replay_state, key, updates)[1]
    learner_state, metrics = jax.lax.cond(
        learning,
        lambda: do_updates(learner_state, replay_state, key, updates),
        lambda: (learner_state, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype),
                                             metrics_shape)))
    metric_sum = jax.tree.map(lambda a, m: a + jnp.where(learning, m, 0.0), metric_sum, metrics)
    return learner_state, metric_sum


def zero_metric_sum(do_updates, state: TrainState) -> dict:
    """Zeros of every seed's summed ``do_updates`` metrics ``[S, ...]``, float32."""
    one_ls = jax.tree.map(lambda x: x[0], state.learner)
    one_rs = jax.tree.map(lambda x: x[0], state.replay)
    mshape = jax.eval_shape(do_updates, one_ls, one_rs, jax.random.PRNGKey(0), state.updates)[1]
    seeds = jax.tree.leaves(state.key)[0].shape[0]
    return jax.tree.map(lambda m: jnp.zeros((seeds,) + m.shape, jnp.float32), mshape)


def iteration(p: ChunkPlan, do_updates, seed: SeedState, learning, updates) -> SeedState:
    """One seed's iteration: ``env_repeats`` env steps, the delay estimate
    (when estimated) and, when ``learning``, ``do_updates`` (the jitted
    :func:`update_steps`)."""
    learner = p.c.learner
    key, k_env, k_upd = jax.random.split(seed.key, 3)
    carry = (seed.env, seed.replay, seed.ep_return, seed.ep_length, seed.stats)
    params = learner.acting_params(seed.learner)
    carry, arrivals = jax.lax.scan(lambda cr, k: env_step(p, cr, k, params, learning),
                                   carry, jax.random.split(k_env, p.env_repeats))
    env_state, replay_state, ep_return, ep_length, stats = carry
    learner_state, estimate = seed.learner, seed.delay_estimate
    if p.c.config.learner.estimated_delay:  # the delays measured so far set the target's PMF
        estimate, learner_state = measure_delays(p, estimate, learner_state, arrivals)
    learner_state, metric_sum = updates_when(do_updates, learning, learner_state, replay_state,
                                             k_upd, updates, seed.metric_sum)
    return SeedState(learner_state, replay_state, env_state, key, ep_return, ep_length, stats,
                     metric_sum, estimate)


def scan_chunk(p: ChunkPlan, do_updates, state: TrainState):
    """``iters_per_chunk`` iterations of every seed (vmapped): the new state
    and the chunk's :class:`ChunkMetrics`."""
    config = p.c.config
    s = config.seeds
    stats0 = (jnp.zeros((s,), jnp.int32), jnp.zeros((s,), jnp.float32), jnp.zeros((s,), jnp.int32))
    msum0 = zero_metric_sum(do_updates, state)
    per_seed = SeedState(state.learner, state.replay, state.env, state.key, state.ep_return,
                         state.ep_length, stats0, msum0, state.delay_estimate)
    one_iteration = functools.partial(iteration, p, do_updates)

    def body(carry, _):
        per_seed, step, updates = carry
        learning = step >= config.warmup_steps
        per_seed = jax.vmap(one_iteration, in_axes=(0, None, None))(per_seed, learning, updates)
        step = step + config.steps_per_iter
        updates = updates + jnp.where(learning, p.updates_per_iter, 0)
        return (per_seed, step, updates), learning

    (per_seed, step, updates), learned = jax.lax.scan(
        body, (per_seed, state.step, state.updates), None, length=config.iters_per_chunk)
    n_learn = jnp.maximum(jnp.sum(learned), 1)
    episodes, return_sum, length_sum = per_seed.stats
    estimate = per_seed.delay_estimate
    metrics = ChunkMetrics(episodes=episodes, return_sum=return_sum, length_sum=length_sum,
                           learner=jax.tree.map(lambda m: m / n_learn, per_seed.metric_sum),
                           delay_pmf=estimated_pmfs(estimate))
    new_state = TrainState(per_seed.learner, per_seed.replay, per_seed.env, per_seed.key,
                           per_seed.ep_return, per_seed.ep_length, step, updates, estimate)
    return new_state, metrics


def make_train_from(c: Components):
    """:func:`make_train`'s ``(init, run_chunk)`` for components already built."""
    p = chunk_plan(c)

    def do_updates(learner_state, replay_state, key, updates):
        return update_steps(p, learner_state, replay_state, key, updates)

    # Behind jit so its trace is cached: the metric-shape queries and the
    # step itself trace the learner once (inlined in the chunk program).
    do_updates = jax.jit(do_updates)

    def init(keys=None):
        return init_state(p, keys)

    def run_chunk(state: TrainState):
        return scan_chunk(p, do_updates, state)

    return init, run_chunk


def make_evaluate(config: TrainConfig, env=None, learner=None):
    """Returns ``evaluate(learner_states, key, env_step=None) -> returns [S,
    eval_episodes]``.

    Deterministic policy, ``eval_episodes`` delayed envs per seed, each run
    to its agent-side episode end (:func:`dadac_jax.training.evaluation.run_episodes`;
    seed ``i`` uses ``split(key, seeds)[i]``). Pure; the caller jits it.
    ``env_step`` (env steps per seed, may be traced): with an observation-delay
    switch, evaluate under the delay in force at that step of training
    (None: the delay an env starts with).
    """
    if env is None or learner is None:
        c = build(config, env)
        env, learner = c.env, c.learner
    act = functools.partial(evaluation.act_on_state, learner, deterministic=True)

    def one_seed(learner_state, key, clock):
        return evaluation.run_episodes(env, act, learner.acting_params(learner_state), key,
                                       config.eval_episodes, clock=clock)

    def evaluate(learner_states, key, env_step=None):
        keys = jax.random.split(key, config.seeds)
        clock = None if env_step is None else config.env_clock(env_step)
        return jax.vmap(one_seed, in_axes=(0, 0, None))(learner_states, keys, clock)

    return evaluate


