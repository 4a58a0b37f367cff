"""The programs of a run whose env steps on the host: a Gymnasium env
(``gym:<id>``, or one passed to :func:`dadac_jax.train`), delayed by
:class:`dadac_envs.host.HostEnvs`.

The learner, replay, delay estimator and their updates are the compiled
functions of the MJX path (:mod:`dadac_jax.training.programs`); only acting
and stepping are on the host. One *iteration* is ``env_repeats`` vector
steps of every seed's ``num_envs`` envs followed by ``updates_per_iter``
updates, as there. Per vector step the host makes one device call,
:func:`absorb_step`: the step's transitions go into replay (and their
arrivals into the delay estimate), the iteration's updates run when it is
the iteration's last step, and the policy picks the next actions, which the
host sends to the envs.

:func:`compile_host_programs` gives the trainer the same :class:`Programs`
as the compiled path (``init``, ``run_chunk``, ``evaluate``), so everything
around them is the trainer's own: presets, progress, logs, checkpoints,
signals, resume and the NaN stop. A Gymnasium env's own state cannot be
saved: a checkpoint holds the learner, replay, keys and counters, and a
resumed run starts fresh episodes (its envs seeded from the run's seed and
the step it resumes at).

Seeds: env ``i`` of seed ``s`` is seeded (simulator and delays) with a
SeedSequence of ``(config.seed + s, i, step)`` at each fresh start (``step``
0, or the step resumed at); evaluation envs from the evaluation's key.
"""

from __future__ import annotations

import functools
import warnings
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dadac_jax.config import TrainConfig
from dadac_jax.core import env_info
from dadac_jax.core.errors import ConfigError, option
from dadac_jax.core.types import Transition
from dadac_jax.training import evaluation
from dadac_jax.training.compiling import Programs
from dadac_jax.training.layout import make_mesh
from dadac_jax.training.memory import check_memory
from dadac_jax.training.programs import (ChunkMetrics, ChunkPlan, Components, TrainState, build,
                                         channel_counts, chunk_plan, estimated_pmfs, init_state,
                                         measure_delays, transition_from_step, update_steps,
                                         updates_when, zero_metric_sum)

__all__ = ["EnvView", "HostStep", "HostPrograms", "Described", "describe", "evaluate_on_host",
           "episode_seeds", "act_deterministic", "compile_host_programs", "is_host_env",
           "host_env_name", "maker", "host_envs"]


class EnvView(NamedTuple):
    """A host run's ``TrainState.env``: what the policy acts on, ``[S, N, ...]``
    (the delayed observation and the state keys of ``info``)."""

    obs: jax.Array
    info: dict


class HostStep(NamedTuple):
    """One vector step as :func:`~dadac_jax.training.programs.transition_from_step`
    reads it (a Brax state's ``obs``, ``reward``, ``done``, ``info``)."""

    obs: Any
    reward: Any
    done: Any
    info: dict


def is_host_env(env) -> bool:
    """Whether ``env`` (a name, an env object, a class or a callable) runs on
    the host: a ``gym:<id>`` name, a Gymnasium env or env class, or a callable
    that is not itself an env (one with ``step`` is a compiled env)."""
    from dadac_envs import host

    if isinstance(env, str):
        return host.is_gym(env)
    if env is None:
        return False
    if _is_gym_env(env):
        return True
    if isinstance(env, type):
        return _is_gym_env(env, cls=True)
    return callable(env) and not hasattr(env, "step")


def _is_gym_env(env, cls: bool = False) -> bool:
    """Whether ``env`` is a Gymnasium env (``cls``: a Gymnasium env class)."""
    try:
        import gymnasium
    except ImportError:
        return False
    return issubclass(env, gymnasium.Env) if cls else isinstance(env, gymnasium.Env)


def host_env_name(env) -> str:
    """The config's env name of a Gymnasium env object or maker: ``gym:<its
    registered id>``, else ``gym:<its class>``."""
    spec = getattr(env, "spec", None)
    if spec is not None and getattr(spec, "id", None):
        return "gym:" + spec.id
    return "gym:" + (type(env).__name__ if _is_gym_env(env) else getattr(env, "__name__", "custom"))


def maker(config: TrainConfig, env=None) -> Callable:
    """``() -> undelayed gymnasium.Env`` of a config (``gym:<id>``), of a
    callable, or of an env object (rebuilt from its registered spec: one
    object cannot serve several envs)."""
    from dadac_envs import host

    kwargs = dict(config.env_kwargs)
    if env is None:
        host.check_registered(config.env)
        return functools.partial(host.make_simulator, config.env, config.episode_length, **kwargs)
    if _is_gym_env(env):
        spec = getattr(env, "spec", None)
        gym = host.require()
        if spec is None or spec.id not in gym.registry:
            raise ConfigError(f"a {type(env).__name__} object without a registered spec cannot be "
                              "copied for every env and evaluation: pass a callable that makes "
                              f"one (train(env=lambda: {type(env).__name__}(...)))")
        limit = {} if config.episode_length is None else {"max_episode_steps": config.episode_length}
        return functools.partial(gym.make, spec, disable_env_checker=True, **limit)
    if config.episode_length is None:
        return env
    gym = host.require()
    return lambda: gym.wrappers.TimeLimit(env(), max_episode_steps=config.episode_length)


def host_envs(config: TrainConfig, make: Callable, count: int, history: int, obs_delay,
              action_delay, vectorization: str = "sync"):
    """``count`` envs of ``make`` for a run of ``config``, delayed by
    ``obs_delay`` and ``action_delay``, keeping ``history`` actions; an env
    delayed by nature reports its arrivals in the estimator's window
    (``K + 1`` bins; 1 without an estimate)."""
    from dadac_envs import host

    reported = config.learner.max_delay if config.learner.estimated_delay else 0
    return host.HostEnvs(make, count, obs_delay, action_delay, name=config.env,
                         action_history=history, vectorization=vectorization,
                         reported_max_delay=reported, packet_ages=config.learner.packet_ages,
                         obs_loss=config.obs_loss, action_loss=config.action_loss,
                         sensor_delays=config.sensor_delays)


def check_host_config(config: TrainConfig) -> None:
    """What a host env cannot do, refused by name before anything is built."""
    from dadac_jax.training import distributed

    if distributed.process_count() > 1:
        raise ConfigError(f"env {config.env!r} steps on the host: multi-process runs "
                          "(jax.distributed) take the compiled envs only (MJX, Playground, "
                          "pendulum, point)")
    if config.obs_delay_switch is not None:
        raise ConfigError(f"{option('obs_delay_switch')} drifts the delay inside the compiled "
                          f"env; env {config.env!r} steps on the host, where it is not offered")


class _StateKeys:
    """The state keys of ``info`` a host run keeps in :class:`EnvView`."""

    def __init__(self, history: int, packet_ages: bool = False):
        asked = {"action_history"} if history else set()
        if packet_ages:
            asked.add("obs_action_age")
        self.keys = tuple(f.name for f in env_info.FIELDS if f.describes == "state"
                          and (not f.optional or f.name in asked))

    def view(self, obs, info: dict, shape) -> EnvView:
        return EnvView(jnp.asarray(obs).reshape(shape + obs.shape[1:]),
                       {k: jnp.asarray(info[k]).reshape(shape + info[k].shape[1:])
                        for k in self.keys})


class _HostComponents(Components):
    """:class:`Components` whose example transition comes from a real reset
    (a Gymnasium env cannot be traced)."""

    def __init__(self, config, env, learner, replay, example: Transition):
        super().__init__(config, env, learner, replay)
        self.__dict__["example_transition"] = example


def _examples(learner, envs, keys: _StateKeys) -> tuple[Transition, EnvView, HostStep]:
    """Zeros shaped as one env's replay transition, its :class:`EnvView` and
    its :class:`HostStep`, from one reset and one step of the envs."""
    obs, info = envs.reset(range(envs.count))
    zero = np.zeros((envs.action_size,), np.float32)
    nobs, reward, done, ninfo = envs.step(np.zeros((envs.count, envs.action_size), np.float32))
    state = HostStep(jnp.asarray(obs[0]), None, None, {k: jnp.asarray(v[0]) for k, v in info.items()})
    nxt = HostStep(jnp.asarray(nobs[0]), jnp.asarray(reward[0]), jnp.asarray(done[0]),
                   {k: jnp.asarray(v[0]) for k, v in ninfo.items()})
    t = transition_from_step(learner, state, jnp.asarray(zero), nxt)
    view = EnvView(state.obs, {k: state.info[k] for k in keys.keys})
    return tuple(jax.tree.map(jnp.zeros_like, x) for x in (t, view, nxt))


def _act(p: ChunkPlan, learner_state, view: EnvView, key, learning, deterministic=False):
    """One seed's actions ``[N, A]`` for its envs' ``view``."""
    learner = p.c.learner
    k_act, k_rand = jax.random.split(key)
    obs = jax.vmap(learner.policy_input)(view.obs, view.info)
    action = learner.act(learner.acting_params(learner_state), obs, k_act,
                         deterministic=deterministic)
    if not deterministic and p.c.config.warmup_actions == "uniform":
        uniform = jax.random.uniform(k_rand, action.shape, jnp.float32, -1.0, 1.0)
        action = jnp.where(learning, action, uniform)
    return action


def first_actions(p: ChunkPlan, state: TrainState, learning):
    """Every seed's actions ``[S, N, A]`` for ``state.env``, and the state with
    its keys advanced."""
    keys = jax.vmap(jax.random.split)(state.key)
    actions = jax.vmap(functools.partial(_act, p), in_axes=(0, 0, 0, None))(
        state.learner, state.env, keys[:, 1], learning)
    return state._replace(key=keys[:, 0]), actions


def absorb_step(p: ChunkPlan, keys: _StateKeys, state: TrainState, action, step: HostStep,
                metric_sum, updates, learn_now, next_learning):
    """One vector step, absorbed: every seed's transitions (``state.env``
    acted on with ``action [S, N, A]``, then ``step``, ``[S, N, ...]``) into
    replay, their arrivals into the delay estimate, the iteration's updates
    when ``learn_now`` (``updates``: the updates made so far, which schedule
    the policy half), and the next actions (``next_learning``: past
    warm-up). Returns ``(state, next actions, metric_sum)``; ``state.step``
    and ``state.updates`` are the host's to advance."""
    config, learner, replay = p.c.config, p.c.learner, p.c.replay
    do_updates = functools.partial(update_steps, p)

    def one(ls, rs, view, key, estimate, msum, a, st):
        key, k_upd, k_act = jax.random.split(key, 3)
        transition = transition_from_step(learner, HostStep(view.obs, None, None, view.info), a, st)
        rs = replay.add(rs, transition)
        if config.learner.estimated_delay:  # one vector step's arrivals, as the compiled path's
            counts = channel_counts(st.info, config.learner.max_delay)
            estimate, ls = measure_delays(p, estimate, ls, tuple(c[None] for c in counts))
        ls, msum = updates_when(do_updates, learn_now, ls, rs, k_upd, updates, msum)
        new_view = EnvView(st.obs, {k: st.info[k] for k in keys.keys})
        next_action = _act(p, ls, new_view, k_act, next_learning)
        return ls, rs, new_view, key, estimate, msum, next_action

    ls, rs, view, key, estimate, msum, next_action = jax.vmap(one)(
        state.learner, state.replay, state.env, state.key, state.delay_estimate, metric_sum,
        action, step)
    state = state._replace(learner=ls, replay=rs, env=view, key=key, delay_estimate=estimate)
    return state, next_action, msum


class HostPrograms:
    """``init``, ``run_chunk`` and ``evaluate`` of a host run (the fields of
    :class:`Programs`), over its :class:`~dadac_envs.host.HostEnvs`."""

    def __init__(self, config: TrainConfig, make: Callable, devices=None):
        self.config, self.make = config, make
        s, n = config.seeds, config.num_envs
        described = describe(config, make)
        self.history, self.keys = described.history, described.keys
        self.view_example, self.step_example = described.view, described.step
        self.envs = host_envs(config, make, s * n, self.history, config.obs_delay,
                              config.action_delay, config.vectorization)
        self.components = _HostComponents(config, self.envs, described.components.learner,
                                          described.components.replay,
                                          described.components.example_transition)
        self.plan = chunk_plan(self.components)
        self.state_shape = described.state_shape
        device = (list(devices) if devices is not None else jax.devices())[0]
        self.mesh = make_mesh(config, [device])
        check_memory(self.components, self.state_shape, mesh=self.mesh)
        self._eval_envs = None
        self._live_step = None  # the step the envs' episodes run at (None: not started)
        self._ep = None  # running agent returns and lengths [S, N] (numpy)
        p, keys = self.plan, self.keys
        self._init = jax.jit(lambda view: init_state(p, env_state=view))
        self._first = jax.jit(functools.partial(first_actions, p))
        self._absorb = jax.jit(functools.partial(absorb_step, p, keys), donate_argnums=(0, 3))
        self._copy = jax.jit(lambda tree: jax.tree.map(jnp.copy, tree))
        self._act_eval = jax.jit(functools.partial(act_deterministic, p.c.learner))
        self._msum0 = jax.jit(functools.partial(zero_metric_sum, functools.partial(update_steps, p)))

    def compile(self) -> None:
        """Compiles every program before the first step (side by side: XLA
        compiles outside the GIL), so no chunk or evaluation waits for one."""
        import concurrent.futures

        config, state = self.config, self.state_shape
        s, n, e = config.seeds, config.num_envs, config.eval_episodes
        spec = lambda shape, dtype: jax.ShapeDtypeStruct(shape, dtype)  # noqa: E731
        batched = lambda tree, lead: jax.tree.map(  # noqa: E731
            lambda x: spec(lead + x.shape, x.dtype), tree)
        action = spec((s, n, self.envs.action_size), jnp.float32)
        step = batched(self.step_example, (s, n))
        msum = jax.eval_shape(self._msum0, state)
        flag = spec((), jnp.bool_)
        jobs = {"init": (self._init, (state.env,)),
                "first": (self._first, (state, flag)),
                "copy": (self._copy, (state,)),
                "zeros": (self._msum0, (state,)),
                "absorb": (self._absorb, (state, action, step, msum, spec((), jnp.int32), flag,
                                          flag))}
        if config.eval_every:
            jobs["act_eval"] = (self._act_eval, (state.learner, batched(self.view_example, (s, e))))
        lowered = {k: fn.lower(*args) for k, (fn, args) in jobs.items()}
        with concurrent.futures.ThreadPoolExecutor(len(lowered)) as pool:
            done = dict(zip(lowered, pool.map(lambda low: low.compile(), lowered.values())))
        self._init, self._first, self._copy = done["init"], done["first"], done["copy"]
        self._msum0, self._absorb = done["zeros"], done["absorb"]
        self._act_eval = done.get("act_eval", self._act_eval)

    # -- the state ---------------------------------------------------------------
    def _seeds(self, step: int) -> list[int]:
        config = self.config
        return [int(np.random.SeedSequence((config.seed + s, i, step)).generate_state(1)[0])
                for s in range(config.seeds) for i in range(config.num_envs)]

    def _start_episodes(self, step: int) -> EnvView:
        obs, info = self.envs.reset(self._seeds(step))
        self._live_step = step
        self._ep = (np.zeros((self.config.seeds, self.config.num_envs), np.float64),
                    np.zeros((self.config.seeds, self.config.num_envs), np.int64))
        return self.keys.view(obs, info, (self.config.seeds, self.config.num_envs))

    def init(self) -> TrainState:
        return self._init(self._start_episodes(0))

    # -- a chunk -------------------------------------------------------------------
    def run_chunk(self, state: TrainState, stop=None):
        """``config.steps_per_chunk`` env steps of every seed from ``state``
        (kept: the chunk works on a copy). Returns the new state and the
        chunk's :class:`ChunkMetrics`; ``(None, None)`` when ``stop`` (a
        :class:`~dadac_jax.runfiles.stop_signals.StopSignals`) has a signal
        before the chunk ends: the chunk is abandoned (its envs have moved
        on; the run stops at ``state``)."""
        config, p = self.config, self.plan
        s, n = config.seeds, config.num_envs
        step, updates = int(state.step), int(state.updates)
        state = self._copy(state)  # the caller keeps its state; the chunk's own is donated
        if self._live_step != step:  # a resumed run: fresh episodes (an env's state is not saved)
            warnings.warn(f"{config.env} runs on the host and its state is not saved: the "
                          f"resumed run starts fresh episodes at step {step} (the learner, "
                          "replay, keys and counters are restored exactly)", stacklevel=2)
            state = state._replace(env=self._start_episodes(step))
        ep_return, ep_length = self._ep
        stats = np.zeros((3, s), np.float64)  # episodes, return sum, length sum
        msum = self._msum0(state)
        learned = 0
        learning = step >= config.warmup_steps
        state, action = self._first(state, learning)
        for _ in range(config.iters_per_chunk):
            learning = step >= config.warmup_steps
            for r in range(p.env_repeats):
                if stop is not None and stop.signum is not None:
                    self._live_step = None  # the envs are mid-chunk: not ``state``'s
                    return None, None
                obs, reward, done, info = self.envs.step(np.asarray(action).reshape(s * n, -1))
                ep_return += reward.reshape(s, n)
                ep_length += 1
                ended = done.reshape(s, n) > 0
                stats += np.stack([ended.sum(1), np.where(ended, ep_return, 0.0).sum(1),
                                   np.where(ended, ep_length, 0).sum(1)])
                ep_return[ended], ep_length[ended] = 0.0, 0
                last = r == p.env_repeats - 1
                next_step = step + config.steps_per_iter if last else step
                host_step = HostStep(*(x.reshape((s, n) + x.shape[1:]) for x in (obs, reward, done)),
                                     {k: v.reshape((s, n) + v.shape[1:]) for k, v in info.items()})
                state, action, msum = self._absorb(
                    state, action, host_step, msum, np.int32(updates), np.bool_(learning and last),
                    np.bool_(next_step >= config.warmup_steps))
            if learning:
                learned += 1
                updates += p.updates_per_iter
            step += config.steps_per_iter
        self._live_step = step
        state = state._replace(step=jnp.int32(step), updates=jnp.int32(updates),
                               ep_return=jnp.asarray(ep_return, jnp.float32),
                               ep_length=jnp.asarray(ep_length, jnp.int32))
        estimate = state.delay_estimate
        metrics = ChunkMetrics(
            episodes=jnp.asarray(stats[0], jnp.int32), return_sum=jnp.asarray(stats[1], jnp.float32),
            length_sum=jnp.asarray(stats[2], jnp.int32),
            learner=jax.tree.map(lambda m: m / max(learned, 1), msum),
            delay_pmf=estimated_pmfs(estimate))
        return state, metrics

    # -- evaluation ------------------------------------------------------------------
    def evaluate(self, learner_states, key) -> jax.Array:
        """Deterministic returns ``[S, eval_episodes]``: every seed's policy on
        fresh delayed envs (:func:`evaluate_on_host`; seed ``i`` from
        ``split(key, seeds)[i]``, as the compiled path splits it)."""
        config = self.config
        if self._eval_envs is None:
            self._eval_envs = host_envs(config, self.make, config.seeds * config.eval_episodes,
                                        self.history, config.obs_delay, config.action_delay,
                                        config.vectorization)
        keys = jax.random.split(key, config.seeds)
        returns = evaluate_on_host(self._eval_envs, self._act_eval, learner_states, keys,
                                   config.eval_episodes)
        return jnp.asarray(returns, jnp.float32)

    def close(self) -> None:
        self.envs.close()
        if self._eval_envs is not None:
            self._eval_envs.close()


class Described(NamedTuple):
    """What a host run's state is made of, from one probe env (:func:`describe`)."""

    components: Components   # learner, replay, the example transition (env: the probe)
    keys: _StateKeys
    history: int
    view: EnvView            # one env's view, zeros
    step: HostStep           # one env's step, zeros
    state_shape: TrainState  # the whole state's shapes


def describe(config: TrainConfig, make: Callable) -> Described:
    """The learner, replay and state shapes of a host run of ``config`` over
    envs of ``make``, from one env, reset and stepped once (a run directory
    is read back without building the run's envs)."""
    history = config.learner.action_history(config.learner_delay())
    keys = _StateKeys(history, config.learner.packet_ages)
    probe = host_envs(config, make, 1, history, config.obs_delay, config.action_delay)
    try:
        if probe.episode_length is None:
            raise ConfigError(f"env {config.env!r} has no time limit: give one "
                              f"({option('episode_length')}); evaluation episodes must end")
        c = build(config, probe)
        example, view, step = _examples(c.learner, probe, keys)
    finally:
        probe.close()
    components = _HostComponents(config, probe, c.learner, c.replay, example)
    shape = (config.seeds, config.num_envs)
    views = jax.tree.map(lambda x: jax.ShapeDtypeStruct(shape + x.shape, x.dtype), view)
    state_shape = jax.eval_shape(
        lambda v: init_state(chunk_plan(components), env_state=v), views)
    return Described(components, keys, history, view, step, state_shape)


def act_deterministic(learner, learner_states, view: EnvView):
    """Every seed's deterministic actions ``[S, E, A]`` for its envs' ``view``."""
    def one(ls, v):
        obs = jax.vmap(learner.policy_input)(v.obs, v.info)
        return learner.act(learner.acting_params(ls), obs, jax.random.PRNGKey(0),
                           deterministic=True)
    return jax.vmap(one)(learner_states, view)


def episode_seeds(key, episodes: int) -> list[int]:
    """The env seeds of one seed's evaluation episodes, from its key."""
    data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    entropy = [int(x) for x in np.asarray(data).ravel()]
    return [int(x) for x in np.random.SeedSequence(entropy).generate_state(episodes)]


def evaluate_on_host(envs, act, learner_states, seed_keys, episodes: int, watch=None):
    """Deterministic returns ``[S, episodes]`` of every seed's policy on
    ``envs`` (``S * episodes`` host envs, seed ``i``'s seeded from
    ``seed_keys[i]``), each episode run to its agent-side end (its time
    limit plus the longest delay bounds it). ``act(learner_states, view)
    -> actions [S, episodes, A]`` (:func:`act_deterministic`).
    ``watch(info, action, reward, alive)``, when given, is called after the
    reset (``action`` and ``reward`` None) and after each step, before
    ``alive [S * episodes]`` drops the envs whose episode that step ended
    (a recording's hook: ``envs.render()`` is the frame of that moment)."""
    keys = _StateKeys(envs.action_history, getattr(envs, "packet_ages", False))
    s = int(np.shape(seed_keys)[0])
    seeds = [x for k in seed_keys for x in episode_seeds(k, episodes)]
    obs, info = envs.reset(seeds)
    returns = np.zeros((s, episodes), np.float64)
    alive = np.ones((s, episodes), bool)
    if watch is not None:
        watch(info, None, None, alive.ravel())
    for _ in range(evaluation.episode_horizon(envs)):
        view = keys.view(obs, info, (s, episodes))
        action = np.asarray(act(learner_states, view)).reshape(s * episodes, -1)
        obs, reward, done, info = envs.step(action)
        returns += np.where(alive, reward.reshape(s, episodes), 0.0)
        if watch is not None:
            watch(info, action, reward, alive.ravel())
        alive &= done.reshape(s, episodes) <= 0
        if not alive.any():
            break
    return returns


def compile_host_programs(config: TrainConfig, env=None, devices=None,
                          check_state=None) -> Programs:
    """The :class:`Programs` of a host run (``env``: None for ``config.env``'s
    ``gym:<id>``, a callable making the undelayed env, or a registered env
    object); ``check_state(state_shape)`` as :func:`compile_programs` takes it."""
    check_host_config(config)
    host = HostPrograms(config, maker(config, env), devices)
    if check_state is not None:
        check_state(host.state_shape)
    host.compile()
    return Programs(host.components, host.mesh, host.state_shape, host.init, host.run_chunk,
                    host.evaluate, stored=False, close=host.close, on_host=True)
