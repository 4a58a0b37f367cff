"""JAX's persistent compilation cache, on by default in a user cache directory.

MJX environments take 10-15 s to compile one humanoid step on CPU; the cache
makes a second start (a resumed run, a rerun of the tests) skip that.
Set ``DADAC_JAX_CACHE_DIR`` to move it, or ``DADAC_JAX_CACHE_DIR=off`` to
disable it. Beside it, :func:`program_dir` holds the traced programs of
:mod:`dadac_jax.training.program_cache` (so a warm start does not trace either); it
follows the compile cache: moved and disabled with it.

Both live in directories private to the user (mode 0700, made so by
:func:`private_dir`). JAX's compilation cache holds compiled machine code by
its nature, which JAX loads and runs: its only protection is that no one else
can write there. The program store holds data only (serialised StableHLO and
JSON) and reads it without any deserialiser that can run code.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import jax


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "dadac_jax" / "jax_compile_cache"


def private_dir(path: str | os.PathLike) -> Path:
    """Makes directory ``path`` private to the user and returns it: missing
    directories on the way are created with mode 0700, and ``path`` itself, if
    it is ours, is set to 0700 (directories above it that existed are left alone)."""
    target = Path(path)
    missing, p = [], target
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    for d in reversed(missing):
        try:
            d.mkdir(mode=0o700)
        except FileExistsError:  # made by a concurrent start
            pass
    st = target.stat()
    if not stat.S_ISDIR(st.st_mode):
        raise NotADirectoryError(str(target))
    if st.st_uid == os.getuid() and stat.S_IMODE(st.st_mode) != 0o700:
        os.chmod(target, 0o700)
    return target


def enable(path: str | os.PathLike | None = None) -> Path | None:
    """Turns on the persistent cache; returns its directory (None if disabled)."""
    env = os.environ.get("DADAC_JAX_CACHE_DIR")
    if env is not None and env.strip().lower() in ("off", "0", "none", ""):
        return None
    target = private_dir(path or env or default_dir())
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
