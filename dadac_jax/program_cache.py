"""Traced programs kept on disk (``jax.export``), so a warm start does not trace.

JAX's persistent compilation cache (:mod:`dadac_jax.compile_cache`) lets a
second start skip XLA compilation, but its key is the lowered program, so
every start still traces and lowers the program first. For the MJX humanoid
train step that is most of a warm start (about 15 s of Python: MJX's jaxprs
traced, then batched over envs and seeds). A :class:`ProgramStore` exports each
program once, stores its serialisation with its argument and result pytree
structures, and a later start deserialises it: no tracing, and the compile of
the deserialised program is a compile-cache hit.

Correctness rests on the key. It covers everything a program can depend on:
the caller's description (the run config), the source of ``dadac_jax`` and
``envs``, the versions of the libraries the programs call, JAX's numerics
flags, ``XLA_FLAGS`` and the devices. A change to any of them gives another
key (a new directory); nothing is looked up by name alone. Entries are
written atomically (temporary file, then rename); an entry that cannot be
read is rebuilt, with a warning.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import os
import pickle
import tempfile
import warnings
from pathlib import Path
from typing import Any, Callable, Optional

import jax
from jax import export

__all__ = ["ProgramStore", "program_key", "source_digest"]

#: Distributions whose code ends up inside the programs.
LIBRARIES = ("jax", "jaxlib", "flax", "optax", "distrax", "chex", "brax", "mujoco", "mujoco-mjx",
             "numpy", "ml_dtypes")
#: JAX flags that change what a traced program computes.
JAX_FLAGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion",
             "jax_default_prng_impl", "jax_threefry_partitionable", "jax_use_shardy_partitioner")
_PACKAGES = ("dadac_jax", "envs")
_FORMAT = 1  # bump when the stored layout changes


@functools.lru_cache(maxsize=None)
def source_digest() -> str:
    """sha256 over the ``.py`` files of ``dadac_jax`` and ``envs`` (paths and bytes)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for pkg in _PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            h.update(str(path.relative_to(root)).encode())
            h.update(b"\0")
            h.update(path.read_bytes())
            h.update(b"\0")
    return h.hexdigest()


def _version(dist: str) -> Optional[str]:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def program_key(description: Any, devices=None) -> str:
    """The store key of programs built from ``description`` (JSON-able) on ``devices``."""
    devices = list(devices if devices is not None else jax.devices())
    parts = {
        "format": _FORMAT,
        "description": description,
        "source": source_digest(),
        "libraries": {d: _version(d) for d in LIBRARIES},
        "jax_flags": {f: str(getattr(jax.config, f, None)) for f in JAX_FLAGS},
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "devices": [(d.platform, d.device_kind, d.id) for d in devices],
    }
    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:32]


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


class StoredFunction:
    """A pure function from pytrees to pytrees, backed by an exported program.

    Call it (under ``jax.jit``, or eagerly) with arguments of the exported
    shapes, dtypes and structure; ``out_shape`` is the result's pytree of
    ``jax.ShapeDtypeStruct``. ``from_store`` says whether it was read back
    (True) or traced and exported by this process (False).
    """

    def __init__(self, name: str, exported: export.Exported, in_tree, out_tree, from_store: bool):
        self.name, self.exported = name, exported
        self.in_tree, self.out_tree, self.from_store = in_tree, out_tree, from_store

    @property
    def out_shape(self):
        return jax.tree.unflatten(self.out_tree, [jax.ShapeDtypeStruct(a.shape, a.dtype)
                                                  for a in self.exported.out_avals])

    def __call__(self, *args):
        leaves, tree = jax.tree.flatten(args)
        if tree != self.in_tree:
            raise ValueError(f"program {self.name!r} takes arguments structured as {self.in_tree}, "
                             f"got {tree}")
        return jax.tree.unflatten(self.out_tree, self.exported.call(*leaves))


class ProgramStore:
    """The programs of one description (a run config) in ``directory/<key>/``."""

    def __init__(self, directory: str | os.PathLike, description: Any, devices=None):
        self.description = description
        self.path = Path(directory) / program_key(description, devices)

    def meta(self) -> Optional[dict]:
        """What the caller stored with :meth:`save_meta` (None if absent or unreadable)."""
        try:
            return json.loads((self.path / "meta.json").read_text())
        except (OSError, ValueError):
            return None

    def save_meta(self, meta: dict) -> None:
        _write_atomic(self.path / "meta.json", json.dumps(meta, sort_keys=True).encode())

    def function(self, name: str, fn: Callable, arg_shapes: Callable[[], tuple]) -> StoredFunction:
        """``fn`` as a :class:`StoredFunction`: read from the store, or traced
        (on ``arg_shapes()``, a tuple of ``jax.ShapeDtypeStruct`` pytrees),
        exported and stored."""
        program, trees = self.path / f"{name}.jaxexport", self.path / f"{name}.trees.pkl"
        if program.is_file() and trees.is_file():
            try:
                in_tree, out_tree = pickle.loads(trees.read_bytes())
                exported = export.deserialize(bytearray(program.read_bytes()))
                return StoredFunction(name, exported, in_tree, out_tree, from_store=True)
            except Exception as e:  # a damaged or foreign entry: rebuild it
                warnings.warn(f"program store entry {program} unreadable ({e!r}); rebuilding it")
        args = tuple(arg_shapes())
        leaves, in_tree = jax.tree.flatten(args)
        box = {}

        def flat(*xs):
            out = fn(*jax.tree.unflatten(in_tree, xs))
            out_leaves, box["out_tree"] = jax.tree.flatten(out)
            return out_leaves

        exported = export.export(jax.jit(flat))(*leaves)
        _write_atomic(program, exported.serialize())
        _write_atomic(trees, pickle.dumps((in_tree, box["out_tree"])))
        return StoredFunction(name, exported, in_tree, box["out_tree"], from_store=False)
