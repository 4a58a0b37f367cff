"""Atomic checkpoints of the full training state (orbax), and resume checks.

A checkpoint directory holds ``step_<N>/`` folders written by orbax (which
writes to a temporary name and renames on commit, so a crash mid-write never
leaves a half checkpoint under a final name) and, beside each, a
``step_<N>.json`` with the config and host-side counters, written to a
temporary file and renamed. A checkpoint counts only when both exist.

A checkpoint from an incompatible config is refused by :func:`check_compatible`
with a message listing every field that differs.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

__all__ = [
    "save",
    "restore",
    "latest",
    "list_steps",
    "check_compatible",
    "IncompatibleCheckpoint",
    "RESUMABLE_FIELDS",
]

#: Config fields a resumed run may change: budgets and host-side schedules.
#: (``replay_size`` is compared through the derived ``replay_capacity_per_env``,
#: the size the saved replay actually has.)
RESUMABLE_FIELDS = frozenset({"total_steps", "eval_every", "eval_episodes", "checkpoint_every",
                              "chunk_steps", "replay_size"})

#: Config fields added after checkpoints were first written, with the value a
#: config without the field means (an older checkpoint stays resumable).
ADDED_FIELDS = {"learner.matmul_dtype": "float32"}

_STEP = re.compile(r"^step_(\d+)$")


class IncompatibleCheckpoint(ValueError):
    """The checkpoint was written by a config this run cannot continue."""


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and k not in ("obs_delay", "action_delay"):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def check_compatible(saved: dict, current: dict, path: str = "") -> None:
    """Raises :class:`IncompatibleCheckpoint` naming each differing field."""
    normal = lambda d: json.loads(json.dumps(d, default=str))  # noqa: E731  (tuples -> lists)
    a, b = _flatten(normal(saved)), _flatten(normal(current))
    a, b = {**ADDED_FIELDS, **a}, {**ADDED_FIELDS, **b}
    diffs = []
    for key in sorted(set(a) | set(b)):
        if key.split(".")[0] in RESUMABLE_FIELDS:
            continue
        if a.get(key, "<missing>") != b.get(key, "<missing>"):
            diffs.append(f"{key}: checkpoint has {a.get(key, '<missing>')!r}, "
                         f"this run has {b.get(key, '<missing>')!r}")
    if diffs:
        raise IncompatibleCheckpoint(
            f"checkpoint {path} was written by another config; it differs in:\n  " + "\n  ".join(diffs))


def list_steps(directory: str | os.PathLike) -> list[int]:
    """Steps of the complete checkpoints in ``directory``, ascending."""
    d = Path(directory)
    if not d.is_dir():
        return []
    steps = []
    for p in d.iterdir():
        m = _STEP.match(p.name)
        if m and p.is_dir() and (d / f"{p.name}.json").is_file():
            steps.append(int(m.group(1)))
    return sorted(steps)


def latest(directory: str | os.PathLike) -> Optional[int]:
    steps = list_steps(directory)
    return steps[-1] if steps else None


def _write_json_atomic(path: Path, payload: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(payload, f, indent=2, default=str)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save(directory: str | os.PathLike, step: int, state: Any, meta: dict, keep: int = 2) -> Path:
    """Writes ``state`` (any pytree of arrays) and ``meta`` for ``step``.

    Blocks until written. Keeps the newest ``keep`` checkpoints.
    """
    d = Path(directory).absolute()
    d.mkdir(parents=True, exist_ok=True)
    target = d / f"step_{int(step)}"
    if target.exists():  # a stale folder without its json from an interrupted save
        shutil.rmtree(target)
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(target, _nonempty_leaves(state))
    checkpointer.wait_until_finished()
    checkpointer.close()
    _write_json_atomic(d / f"step_{int(step)}.json", dict(meta, step=int(step)))
    for old in list_steps(d)[:-keep] if keep > 0 else []:
        (d / f"step_{old}.json").unlink(missing_ok=True)
        shutil.rmtree(d / f"step_{old}", ignore_errors=True)
    return target


def load_meta(directory: str | os.PathLike, step: int) -> dict:
    with open(Path(directory) / f"step_{int(step)}.json") as f:
        return json.load(f)


def restore(directory: str | os.PathLike, step: int, like: Any) -> Any:
    """Reads the state saved at ``step`` into the structure, shapes, dtypes and
    shardings of ``like`` (a pytree of arrays or ``jax.ShapeDtypeStruct``)."""
    target = Path(directory).absolute() / f"step_{int(step)}"

    def abstract(x):
        sharding = getattr(x, "sharding", None)
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)

    leaves, treedef = jax.tree.flatten(like)
    checkpointer = ocp.StandardCheckpointer()
    try:
        stored = checkpointer.restore(target, _nonempty_leaves(jax.tree.unflatten(
            treedef, [abstract(x) for x in leaves])))
    finally:
        checkpointer.close()
    out = [stored.get(_leaf_name(i)) if _size(x) else jnp.zeros(x.shape, x.dtype)
           for i, x in enumerate(leaves)]
    return jax.tree.unflatten(treedef, out)


def _size(x) -> int:
    return int(np.prod(x.shape, dtype=np.int64))


def _leaf_name(i: int) -> str:
    return f"leaf_{i:05d}"


def _nonempty_leaves(tree) -> dict:
    """The leaves of ``tree`` by flat index, without zero-size arrays (which
    orbax cannot store; MJX states have some). Restore refills them."""
    return {_leaf_name(i): x for i, x in enumerate(jax.tree.leaves(tree)) if _size(x)}
