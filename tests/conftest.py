"""Test-wide settings: float32 determinism on CPU, the persistent compile
cache (where ``DADAC_JAX_CACHE_DIR`` says, as for a run) keeping every program
the tests compile, however small, and the session fixtures of
:mod:`tests.support.fixtures`."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

from dadac_jax.training import compile_cache  # noqa: E402

if compile_cache.enable() is not None:
    # The tests compile hundreds of small programs (an env step, one update):
    # kept too, a second run of the suite reads them back instead.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)

pytest_plugins = ["tests.support.fixtures"]
