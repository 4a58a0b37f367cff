"""Traced programs kept on disk (``jax.export``), so a warm start does not trace.

JAX's persistent compilation cache (:mod:`dadac_jax.training.compile_cache`) lets a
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
key (a new directory); nothing is looked up by name alone.

The store holds data only, and nothing read from it can run code: an entry
is ``<name>.jaxexport`` (``jax.export``'s serialised StableHLO) and
``<name>.trees.json``, its pytree structures as plain JSON (node type names,
JSON-able node data such as dict keys, children) with the sha256 of the
program. No pickle: a node type is looked up by name among the modules already
imported from a fixed list of packages (:data:`TRUSTED_MODULES`), nothing is
imported or evaluated, and a structure is rebuilt only where it re-encodes to
exactly the stored JSON and has the program's number of leaves. Entries are
written atomically (temporary file, then rename) in directories private to
the user (0700). An entry that cannot be read, or that does not match what
the caller expects (:meth:`ProgramStore.function`'s ``arg_shapes`` and
``check``), is traced again and overwritten, with a warning; so is a
``meta.json`` that is not what :meth:`ProgramStore.meta` asks for.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import math
import os
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

import jax
import numpy as np
from jax import export
from jax._src import tree_util as _tree_util

from dadac_jax.training.compile_cache import private_dir

__all__ = ["ProgramStore", "StoredFunction", "program_key", "source_digest", "same_shapes",
           "encode_tree", "decode_tree"]

#: Distributions whose code ends up inside the programs.
LIBRARIES = ("jax", "jaxlib", "flax", "optax", "chex", "brax", "mujoco", "mujoco-mjx",
             "playground", "numpy", "ml_dtypes")
#: JAX flags that change what a traced program computes.
JAX_FLAGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion",
             "jax_default_prng_impl", "jax_threefry_partitionable", "jax_use_shardy_partitioner")
#: Packages whose classes may be named as pytree node types in a stored structure.
TRUSTED_MODULES = ("dadac_jax", "dadac_envs", "brax", "mujoco", "mujoco_playground", "flax", "optax",
                   "jax", "jaxlib", "chex", "collections", "builtins")
#: Classes that node data may hold, built from one numpy array (kept as ``.array``):
#: MJX keeps its models' static arrays so.
ARRAY_WRAPPERS = ("mujoco.mjx._src.dataclasses:_NumPyArrayHashWrapper",)
_DTYPES = {n: np.dtype(n) for n in ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16",
                                    "uint32", "uint64", "float16", "float32", "float64")}
_PACKAGES = ("dadac_jax", "envs")
_FORMAT = 2  # bump when the stored layout changes


@functools.lru_cache(maxsize=None)
def source_digest() -> str:
    """sha256 over the ``.py`` files of ``dadac_jax`` and ``envs`` (paths and bytes)."""
    root = Path(__file__).resolve().parents[2]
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
    private_dir(path.parent)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _dumps(doc: Any) -> str:
    """Canonical JSON (what is stored, and what round trips are compared in)."""
    return json.dumps(doc, sort_keys=True, allow_nan=False, separators=(",", ":"))


def _type_name(typ: type) -> str:
    return f"{typ.__module__}:{typ.__qualname__}"


def _resolve_type(name: Any) -> type:
    """The class ``"module:qualname"`` names, found in a module already imported
    from :data:`TRUSTED_MODULES`. Imports nothing and runs no attribute hooks
    (looks names up in ``vars``); anything else raises ValueError."""
    if type(name) is not str or name.count(":") != 1:
        raise ValueError(f"bad type name {name!r:.80}")
    if name == "builtins:NoneType":
        return type(None)
    module, qualname = name.split(":")
    if not any(module == m or module.startswith(m + ".") for m in TRUSTED_MODULES):
        raise ValueError(f"type {name!r:.80} is not from a trusted package")
    obj: Any = sys.modules.get(module)
    for part in qualname.split("."):
        if not isinstance(obj, (type(sys), type)):
            obj = None
            break
        obj = vars(obj).get(part)
    if (not isinstance(obj, type) or obj.__module__ != module
            or obj.__qualname__ != qualname):
        raise ValueError(f"no class {name!r:.80} among the imported modules")
    return obj


def _encode_data(x: Any) -> Any:
    """Node data as JSON: scalars, lists, ``{"tuple": [...]}``, numpy scalars and
    arrays of plain dtypes, and :data:`ARRAY_WRAPPERS`. TypeError otherwise."""
    t = type(x)
    if x is None or t in (bool, int, str):
        return x
    if t is float:
        if not math.isfinite(x):
            raise TypeError(f"cannot store the float {x}")
        return x
    if t is list:
        return [_encode_data(v) for v in x]
    if t is tuple:
        return {"tuple": [_encode_data(v) for v in x]}
    if t is np.ndarray and x.dtype.name in _DTYPES:
        return {"ndarray": [x.dtype.name, list(x.shape), x.tolist()]}
    if isinstance(x, np.generic) and x.dtype.name in _DTYPES and t is x.dtype.type:
        return {"scalar": [x.dtype.name, x.item()]}
    if _type_name(t) in ARRAY_WRAPPERS:
        return {"wrapped": [_type_name(t), _encode_data(x.array)]}
    raise TypeError(f"cannot store node data of type {_type_name(t)}")


def _decode_data(x: Any) -> Any:
    """Inverse of :func:`_encode_data`; ValueError on anything it does not write."""
    if x is None or type(x) in (bool, int, float, str):
        return x
    if type(x) is list:
        return [_decode_data(v) for v in x]
    if type(x) is dict and len(x) == 1:
        (tag, v), = x.items()
        if tag == "tuple" and type(v) is list:
            return tuple(_decode_data(e) for e in v)
        if tag == "ndarray" and type(v) is list and len(v) == 3 and v[0] in _DTYPES:
            return np.array(v[2], dtype=_DTYPES[v[0]]).reshape(v[1])
        if tag == "scalar" and type(v) is list and len(v) == 2 and v[0] in _DTYPES:
            return _DTYPES[v[0]].type(v[1])
        if tag == "wrapped" and type(v) is list and len(v) == 2 and v[0] in ARRAY_WRAPPERS:
            array = _decode_data(v[1])
            if type(array) is not np.ndarray:
                raise ValueError("a wrapped array that is not an array")
            return _resolve_type(v[0])(array)
    raise ValueError(f"unknown node data {x!r:.80}")


def encode_tree(tree) -> Any:
    """A PyTreeDef as JSON: ``None`` for a leaf, else ``{"type": "module:qualname",
    "data": node data, "children": [...]}``. TypeError where it cannot be."""
    node = tree.node_data()
    if node is None:
        return None
    typ, data = node
    return {"type": _type_name(typ), "data": _encode_data(data),
            "children": [encode_tree(c) for c in tree.children()]}


def _build(doc: Any, leaves) -> Any:
    """The pytree ``doc`` describes, taking its leaves from the iterator ``leaves``;
    nodes are made by their registered unflatten functions (jax's namedtuple rule
    for unregistered tuple subclasses)."""
    if doc is None:
        leaf = next(leaves, leaves)
        if leaf is leaves:
            raise ValueError("more leaves than the program has")
        return leaf
    if type(doc) is not dict or set(doc) != {"type", "data", "children"} \
            or type(doc["children"]) is not list:
        raise ValueError(f"malformed tree node {doc!r:.80}")
    typ, data = _resolve_type(doc["type"]), _decode_data(doc["data"])
    children = tuple(_build(c, leaves) for c in doc["children"])
    entry = _tree_util._registry.get(typ)
    if entry is not None:
        try:
            return entry.from_iter(data, children)
        except Exception as e:  # the node's own unflatten function refuses this data
            raise ValueError(f"no {doc['type']} from this data ({e!r:.200})") from None
    if issubclass(typ, tuple) and hasattr(typ, "_fields") and data is None:
        return typ(*children)
    raise ValueError(f"{doc['type']} is not a pytree node type")


def decode_tree(doc: Any, avals):
    """The PyTreeDef that JSON ``doc`` (from :func:`encode_tree`) describes, for a
    program whose leaves are ``avals``. Built from Python objects (never from
    unchecked node data), and checked: exactly ``avals``'s leaves, in order, and
    re-encoding gives ``doc``. Returns ``(treedef, the tree of
    jax.ShapeDtypeStruct)``; raises ValueError otherwise."""
    placeholders = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in avals]
    try:
        shapes = _build(doc, iter(placeholders))
        leaves, tree = jax.tree.flatten(shapes)
        if len(leaves) != len(avals) or any(x is not y for x, y in zip(leaves, placeholders)):
            raise ValueError(f"the structure has {len(leaves)} leaves, the program {len(avals)}")
        if _dumps(encode_tree(tree)) != _dumps(doc):
            raise ValueError("the structure does not round-trip")
    except ValueError:
        raise
    except Exception as e:  # data that numpy or the encoder chokes on
        raise ValueError(f"bad structure ({e!r:.200})") from None
    return tree, shapes


def same_shapes(a, b) -> bool:
    """Whether pytrees ``a`` and ``b`` have one structure and leaves of the same
    shapes and dtypes (arrays, ``jax.ShapeDtypeStruct`` or avals)."""
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    return ta == tb and all((x.shape, x.dtype) == (y.shape, y.dtype) for x, y in zip(la, lb))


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
    def in_shape(self):
        return jax.tree.unflatten(self.in_tree, [jax.ShapeDtypeStruct(a.shape, a.dtype)
                                                 for a in self.exported.in_avals])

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


def _read_entry(name: str, program: Path, trees: Path) -> StoredFunction:
    """The entry in ``program`` and ``trees``; ValueError (saying why) if unsound."""
    blob = program.read_bytes()
    try:
        doc = json.loads(trees.read_text())
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise ValueError(f"{trees.name} is not JSON ({e})") from None
    if type(doc) is not dict or set(doc) != {"program_sha256", "in", "out"}:
        raise ValueError(f"{trees.name} is not a structure record")
    if doc["program_sha256"] != hashlib.sha256(blob).hexdigest():
        raise ValueError(f"it is not the program {trees.name} describes")
    exported = export.deserialize(bytearray(blob))
    try:
        in_tree, _ = decode_tree(doc["in"], exported.in_avals)
        out_tree, _ = decode_tree(doc["out"], exported.out_avals)
    except Exception as e:  # what a node type's unflatten function makes of bad data
        raise ValueError(f"{trees.name}: {e!r}") from None
    return StoredFunction(name, exported, in_tree, out_tree, from_store=True)


def _mismatch(fn: StoredFunction, arg_shapes, check) -> Optional[str]:
    """Why a read-back ``fn`` is not what the caller expects (None if it is)."""
    try:
        if arg_shapes is not None and not same_shapes(fn.in_shape, tuple(arg_shapes())):
            return "its arguments differ from those expected (structure, shapes or dtypes)"
        return check(fn) if check is not None else None
    except Exception as e:  # a check that cannot even look at the entry
        return repr(e)


def _check_meta(meta: Any, fields: Mapping[str, tuple]) -> dict:
    """``meta``'s ``fields``, each an int in ``[lo, hi]``; ValueError otherwise."""
    if type(meta) is not dict:
        raise ValueError(f"not a JSON object but {type(meta).__name__}")
    for key, (lo, hi) in fields.items():
        value = meta.get(key)
        if type(value) is not int or not lo <= value <= hi:
            raise ValueError(f"{key} is {value!r:.40}, not an int in [{lo}, {hi}]")
    return {key: meta[key] for key in fields}


class ProgramStore:
    """The programs of one description (a run config) in ``directory/<key>/``."""

    def __init__(self, directory: str | os.PathLike, description: Any, devices=None):
        self.description = description
        self.path = Path(directory) / program_key(description, devices)
        self._loaded: dict = {}  # name -> StoredFunction or None: entries read back

    def files(self, name: str) -> tuple[Path, Path]:
        """The two files of entry ``name``: the program and its structures."""
        return self.path / f"{name}.jaxexport", self.path / f"{name}.trees.json"

    def meta(self, fields: Mapping[str, tuple]) -> Optional[dict]:
        """What the caller stored with :meth:`save_meta`, restricted to ``fields``
        (``{key: (lo, hi)}``: each an int in that range). None if absent; None
        with a warning if it is not a JSON object with those fields."""
        path = self.path / "meta.json"
        if not path.is_file():
            return None
        try:
            return _check_meta(json.loads(path.read_text()), fields)
        except (OSError, ValueError, RecursionError) as e:
            warnings.warn(f"program store file {path} unusable ({e}); rebuilding it")
            return None

    def save_meta(self, meta: dict) -> None:
        _write_atomic(self.path / "meta.json", _dumps(meta).encode())

    def load(self, name: str) -> Optional[StoredFunction]:
        """Entry ``name`` read back (once, until :meth:`function` rewrites it): None
        if absent, or, with a warning, if unsound (damaged, or not the program its
        structures describe)."""
        if name not in self._loaded:
            program, trees = self.files(name)
            got = None
            if program.is_file() and trees.is_file():
                try:
                    got = _read_entry(name, program, trees)
                except Exception as e:  # a damaged or foreign entry: rebuild it
                    warnings.warn(f"program store entry {program} unreadable ({e}); rebuilding it")
            self._loaded[name] = got
        return self._loaded[name]

    def function(self, name: str, fn: Callable, arg_shapes: Optional[Callable[[], tuple]],
                 check: Optional[Callable[[StoredFunction], Optional[str]]] = None,
                 rebuild: bool = False) -> StoredFunction:
        """``fn`` as a :class:`StoredFunction`: read from the store, or traced
        (on ``arg_shapes()``, a tuple of ``jax.ShapeDtypeStruct`` pytrees),
        exported and stored.

        A read-back entry is used only if its arguments match ``arg_shapes()``
        (called then too: keep it cheap; None skips that check) and
        ``check(entry)`` gives None (else the reason it is wrong); otherwise,
        or with ``rebuild``, ``fn`` is traced and the entry overwritten.
        """
        got = None if rebuild else self.load(name)
        if got is not None:
            reason = _mismatch(got, arg_shapes, check)
            if reason is None:
                return got
            warnings.warn(f"program store entry {self.files(name)[0]} does not match this build "
                          f"({reason}); rebuilding it")
        args = tuple(arg_shapes())
        leaves, in_tree = jax.tree.flatten(args)
        box = {}

        def flat(*xs):
            out = fn(*jax.tree.unflatten(in_tree, xs))
            out_leaves, box["out_tree"] = jax.tree.flatten(out)
            return out_leaves

        exported = export.export(jax.jit(flat))(*leaves)
        made = StoredFunction(name, exported, in_tree, box["out_tree"], from_store=False)
        self._loaded.pop(name, None)  # a later call reads the new entry back
        try:  # only what reads back as these very structures is stored
            doc = {"in": encode_tree(in_tree), "out": encode_tree(made.out_tree)}
            if (decode_tree(doc["in"], exported.in_avals)[0] != in_tree
                    or decode_tree(doc["out"], exported.out_avals)[0] != made.out_tree):
                raise ValueError("they do not read back as themselves")
        except Exception as e:
            warnings.warn(f"program {name!r} not stored: its pytree structures cannot be ({e})")
            return made
        blob = exported.serialize()
        program, trees = self.files(name)
        _write_atomic(trees, _dumps({"program_sha256": hashlib.sha256(blob).hexdigest(),
                                     **doc}).encode())
        _write_atomic(program, blob)
        return made
