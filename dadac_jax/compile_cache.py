"""JAX's persistent compilation cache, on by default in a user cache directory.

MJX environments take 10-15 s to compile one humanoid step on CPU; the cache
makes a second start (a resumed run, a rerun of the tests) skip that.
Set ``DADAC_JAX_CACHE_DIR`` to move it, or ``DADAC_JAX_CACHE_DIR=off`` to
disable it. Beside it, :func:`program_dir` holds the traced programs of
:mod:`dadac_jax.program_cache` (so a warm start does not trace either); it
follows the compile cache: moved and disabled with it.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "dadac_jax" / "jax_compile_cache"


def enable(path: str | os.PathLike | None = None) -> Path | None:
    """Turns on the persistent cache; returns its directory (None if disabled)."""
    env = os.environ.get("DADAC_JAX_CACHE_DIR")
    if env is not None and env.strip().lower() in ("off", "0", "none", ""):
        return None
    target = Path(path or env or default_dir())
    target.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(target))
    # Cache everything that took real compile time, including small programs.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return target


def program_dir() -> Path | None:
    """Where traced programs are stored: ``<compile cache>_programs`` beside the
    compilation cache JAX is using now (None while that cache is off)."""
    current = jax.config.jax_compilation_cache_dir
    if not current:
        return None
    path = Path(current)
    return path.parent / (path.name + "_programs")
