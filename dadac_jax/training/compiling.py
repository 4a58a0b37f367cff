"""Compiling a config's programs, as fast as a start can.

Traced programs are read back from the program store
(:mod:`dadac_jax.training.program_cache`) when a previous start left them, and the
init, chunk and evaluation programs compile concurrently, with the XLA
options of :func:`compiler_options`.
"""

from __future__ import annotations

import concurrent.futures
import functools
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from dadac_jax.config import TrainConfig
from dadac_jax.training.layout import make_mesh, shardings
from dadac_jax.training.memory import check_memory
from dadac_jax.training.programs import Components, TrainState, make_train_from, build, make_evaluate

__all__ = ["Programs", "compile_programs", "compiler_options", "NO_YNN"]

#: XLA CPU options with YNNPACK fusions off: dots go to Eigen (see :func:`compiler_options`).
NO_YNN = {"xla_cpu_experimental_ynn_fusion_type": ""}


def compiler_options(config: TrainConfig, mesh: jax.sharding.Mesh) -> dict | None:
    """The XLA options a config's programs compile with: :data:`NO_YNN` on CPU
    for a float32 learner with the exact value correction (dadac and sac_vc
    with neither ``offset_samples`` nor segments), else XLA's defaults (None).

    Eigen's dots are the faster ones for the exact correction's large target
    matmuls (``K + 1`` next observations per window) on CPU; SAC-sized
    target matmuls keep XLA's defaults, and bfloat16 always does (YNNPACK
    runs its dots on AMX). docs/benchmarks.md ("End to end") has the
    measurements. Compile options are part of the compilation
    cache's key; the program store holds traced programs, which they do
    not change.
    """
    learner = config.learner
    exact = (learner.value_correction and learner.offset_samples is None
             and learner.segment_length == 1)
    cpu = all(d.platform == "cpu" for d in mesh.devices.flat)
    return dict(NO_YNN) if cpu and exact and learner.matmul_dtype == "float32" else None


class Programs(NamedTuple):
    """A config's compiled programs (from :func:`compile_programs`).

    ``init() -> TrainState`` and ``run_chunk(state) -> (state, ChunkMetrics)``
    (its input not donated: the caller may keep it) are compiled, and so is
    ``evaluate(learner_states, key)`` (``(learner_states, key, env_step)``
    with an observation-delay switch) when the config evaluates
    (``eval_every > 0``; else it compiles at its first call). ``state_shape``
    is the state's pytree of ``jax.ShapeDtypeStruct`` with its shardings.
    ``stored`` says whether the traced programs came from the program store
    (no tracing this start). ``close()`` releases what the programs hold
    (a host run's envs; nothing for compiled ones). ``on_host``: the env
    steps on the host (:mod:`dadac_jax.training.host_loop`), and
    ``run_chunk(state, stop)`` abandons the chunk, returning ``(None,
    None)``, once ``stop`` (a :class:`~dadac_jax.runfiles.stop_signals.StopSignals`)
    has a signal.
    """

    components: Components
    mesh: jax.sharding.Mesh
    state_shape: TrainState
    init: Callable
    run_chunk: Callable
    evaluate: Callable
    stored: bool
    close: Callable = lambda: None
    on_host: bool = False


def compile_programs(config: TrainConfig, env=None, devices=None, store_dir="default",
                     check_state=None) -> Programs:
    """Builds, traces and compiles everything a training run needs before its
    first update, as fast as a start can.

    * On one device, and unless ``env`` is an object (not described by the
      config), the traced programs live in a :class:`~dadac_jax.training.program_cache.ProgramStore`
      (``store_dir``; ``"default"``: :func:`dadac_jax.training.compile_cache.program_dir`,
      None while the compilation cache is off): a warm start reads them back
      instead of tracing (with the env's observation size recorded beside
      them), and their compiles are compilation-cache hits. What is read back
      is checked against the rest: the record's observation size against the
      stored ``init``'s states, ``run_chunk``'s argument and result state
      against ``init``'s result, ``evaluate``'s arguments against
      ``(state.learner, key)``. An entry that is unreadable, fails those
      checks or fails to compile is traced again and overwritten, with a
      warning (as is a record that is not what it should be).
    * ``init``, ``run_chunk`` and, when the config evaluates, ``evaluate``
      compile concurrently (XLA compiles outside the GIL; ``evaluate``'s
      compile also overlaps the other two's tracing), so a cold start waits
      for the longest compile, not the sum, and no evaluation stalls the run
      to compile.
    * Every program compiles with :func:`compiler_options`.

    ``check_state(state_shape)``, when given, runs beside the memory check,
    before anything compiles (the trainer's disk-space check).
    """
    mesh = make_mesh(config, devices)
    store = _open_store(config, env, mesh, store_dir)
    meta = _trusted_meta(store)
    c = build(config, env, obs_size=meta["obs_size"] if meta else None)
    init, run_chunk = make_train_from(c)
    evaluate = make_evaluate(config, c.env, c.learner)
    options = compiler_options(config, mesh)
    key_shape = jax.ShapeDtypeStruct((2,), jnp.uint32)
    # with an observation-delay switch, evaluate also takes the env step it evaluates at
    eval_extra = (jax.ShapeDtypeStruct((), jnp.int32),) if config.obs_switch is not None else ()
    eval_shapes = lambda learner_shape: (learner_shape, key_shape, *eval_extra)  # noqa: E731

    if store is None:
        traced = _Traced(init, run_chunk, functools.partial(_lower_traced, evaluate, options,
                                                            eval_shapes), None, None)
        state_shape = jax.eval_shape(init)
    else:
        retrace = functools.partial(_stored_programs, store, c, init, run_chunk)
        traced = _Traced(*retrace(), functools.partial(_lower_stored, store, evaluate, options,
                                                       eval_shapes), store, retrace)
        state_shape = traced.init.out_shape
        if meta is None:
            store.save_meta({"obs_size": c.learner.obs_size})
    check_memory(c, state_shape, mesh=mesh)  # shapes only: nothing allocated or compiled yet
    if check_state is not None:
        check_state(state_shape)

    compiled, traced = _compile_all(config, traced, state_shape, mesh, options)
    stored = (store is not None and meta is not None and traced.init.from_store
              and traced.run_chunk.from_store)
    return Programs(c, mesh, compiled.state_shape, compiled.init, compiled.run_chunk,
                    compiled.evaluate, stored=stored)


class _Traced(NamedTuple):
    """A config's traced programs, before compiling: ``init`` and
    ``run_chunk`` (functions, or the store's read-back programs),
    ``lower_evaluate(learner_shape)`` (evaluate lowered for those learner
    states), the program store they came from and ``retrace(rebuild=True)``
    (the store's ``init`` and ``run_chunk`` traced again), both None
    without a store."""

    init: Callable
    run_chunk: Callable
    lower_evaluate: Callable
    store: Optional[Any]
    retrace: Optional[Callable]


class _Compiled(NamedTuple):
    """A config's compiled programs (:class:`Programs`' fields)."""

    init: Callable
    run_chunk: Callable
    evaluate: Callable
    state_shape: TrainState   # with its shardings


def _open_store(config: TrainConfig, env, mesh: jax.sharding.Mesh, store_dir):
    """The program store of a config (None where programs are not stored:
    several devices, an env object, no ``store_dir``)."""
    from dadac_jax.training import compile_cache, program_cache

    if store_dir == "default":
        store_dir = compile_cache.program_dir()
    if store_dir is not None and env is None and mesh.size == 1:
        return program_cache.ProgramStore(store_dir, config.to_dict(), list(mesh.devices.flat))
    return None


def _obs_mismatch(init_fn, obs_size):
    """Why ``init_fn``'s states do not hold ``obs_size`` observations (None: they do)."""
    try:
        width = init_fn.out_shape.env.obs.shape[-1]
    except Exception:
        width = None
    return None if width == obs_size else f"init's observations: {width} wide, not {obs_size}"


def _trusted_meta(store):
    """The store's record (the env's observation size), trusted only where
    the stored ``init`` agrees with it; else None (with a warning where a
    stored ``init`` disagrees)."""
    import warnings

    meta = store.meta({"obs_size": (1, 1 << 20)}) if store is not None else None
    if meta is not None:
        stored_init = store.load("init")
        why = "no init" if stored_init is None else _obs_mismatch(stored_init, meta["obs_size"])
        if why is not None:
            if stored_init is not None:
                warnings.warn(f"program store file {store.path / 'meta.json'} disagrees with the "
                              f"stored init ({why}); rebuilding it")
            meta = None
    return meta


def _stored_programs(store, c: Components, init, run_chunk, rebuild=False):
    """``init`` and ``run_chunk`` from the store, read back where they check
    out (else traced and stored)."""
    from dadac_jax.training import program_cache

    init_fn = store.function("init", init, lambda: (), rebuild=rebuild,
                             check=lambda f: _obs_mismatch(f, c.learner.obs_size))
    state = init_fn.out_shape
    run_fn = store.function(
        "run_chunk", run_chunk, lambda: (state,), rebuild=rebuild,
        check=lambda f: None if program_cache.same_shapes(f.out_shape[0], state)
        else "its result's state differs from its argument")
    return init_fn, run_fn


def _lower_traced(evaluate, options, eval_shapes, learner_shape):
    """``evaluate`` lowered for these (sharded) learner states and a key."""
    return jax.jit(evaluate, compiler_options=options).lower(*eval_shapes(learner_shape))


def _lower_stored(store, evaluate, options, eval_shapes, learner_shape):
    """:func:`_lower_traced` of the store's ``evaluate``: read back where it
    lowers here, else traced again."""
    import warnings

    shapes = lambda: eval_shapes(learner_shape)  # noqa: E731
    lower = lambda fn: jax.jit(fn, compiler_options=options).lower(*shapes())  # noqa: E731
    fn = store.function("evaluate", evaluate, shapes)
    try:  # a stored program that cannot run here fails to lower
        return lower(fn)
    except Exception as e:
        if not fn.from_store:
            raise
        warnings.warn(f"program store entry {store.files('evaluate')[0]} failed to "
                      f"lower ({e!r}); tracing it again")
        return lower(store.function("evaluate", evaluate, shapes, rebuild=True))


def _with_shardings(state_shape, mesh: jax.sharding.Mesh):
    """A state's shardings, and its shapes carrying them."""
    sh = shardings(state_shape, mesh)
    return sh, jax.tree.map(lambda s, d: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=d),
                            state_shape, sh)


def _compile_init_and_chunk(init_fn, run_fn, state_shape, mesh, options, pool):
    """``(init, run_chunk, sharded state shapes)``, compiled side by side in ``pool``."""
    sh, state_shape = _with_shardings(state_shape, mesh)
    init_j = jax.jit(init_fn, out_shardings=sh, compiler_options=options)
    # Not donated: the trainer keeps the last completed state while the next chunk runs.
    run_j = jax.jit(run_fn, in_shardings=(sh,), compiler_options=options)
    # Lowering is Python (serial); the compiles then overlap.
    lowered = (init_j.lower(), run_j.lower(state_shape))
    init_c, run_c = pool.map(lambda low: low.compile(), lowered)
    return init_c, run_c, state_shape


def _compile_all(config: TrainConfig, traced: _Traced, state_shape, mesh, options):
    """The three programs compiled concurrently (``evaluate`` lazily, at its
    first call, for a config that never evaluates); stored programs that
    fail to compile are traced again. Returns the compiled programs and the
    traced ones they came from."""
    import warnings

    learner_shape = _with_shardings(state_shape, mesh)[1].learner
    with concurrent.futures.ThreadPoolExecutor(3) as pool:
        # evaluate first: its compile overlaps the tracing and compiles of the other two
        eval_future = (pool.submit(traced.lower_evaluate(learner_shape).compile)
                       if config.eval_every else None)
        try:
            init_c, run_c, state_shape = _compile_init_and_chunk(
                traced.init, traced.run_chunk, state_shape, mesh, options, pool)
        except Exception as e:
            store = traced.store
            if store is None or not (traced.init.from_store or traced.run_chunk.from_store):
                raise
            warnings.warn(f"program store entries {store.files('init')[0]} and "
                          f"{store.files('run_chunk')[0]} failed to compile ({e!r}); "
                          "tracing them again")
            init_fn, run_fn = traced.retrace(rebuild=True)
            traced = traced._replace(init=init_fn, run_chunk=run_fn)
            init_c, run_c, state_shape = _compile_init_and_chunk(
                init_fn, run_fn, init_fn.out_shape, mesh, options, pool)
    if eval_future is not None:
        eval_c = eval_future.result()
    else:  # a config that never evaluates: compiled for the caller's first evaluation
        lazy = functools.lru_cache(maxsize=None)(
            lambda: traced.lower_evaluate(learner_shape).compile())
        eval_c = lambda *args: lazy()(*args)  # noqa: E731
    return _Compiled(init_c, run_c, eval_c, state_shape), traced
