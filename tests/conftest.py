"""Test-wide settings: float32 determinism on CPU and a persistent compile cache."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

from dadac_jax.training import compile_cache  # noqa: E402

compile_cache.enable()
