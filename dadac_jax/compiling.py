"""Compiling a config's programs, as fast as a start can.

Traced programs are read back from the program store
(:mod:`dadac_jax.program_cache`) when a previous start left them, and the
init and chunk programs compile concurrently.
"""

from __future__ import annotations

import concurrent.futures
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from dadac_jax.config import TrainConfig
from dadac_jax.layout import make_mesh, shardings
from dadac_jax.memory import check_memory
from dadac_jax.programs import Components, TrainState, _make_train, build, make_evaluate

__all__ = ["Programs", "compile_programs"]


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


