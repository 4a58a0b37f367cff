"""Atomic, verified checkpoints of the full training state (orbax), and resume checks.

A checkpoint directory holds ``step_<N>/`` folders written by orbax (which
writes to a temporary name and renames on commit) and, beside each, a record
``step_<N>.json``: the config, the host-side counters and the size and
sha256 of every file in ``step_<N>/``. The record is written last (temporary
file, fsync, rename), so a checkpoint counts only once all of its data is on
disk. :func:`verify` re-reads the files against the record; :func:`newest_intact`
is what a resume uses: the newest checkpoint that verifies, with a warning
naming each newer one that does not and what is wrong with it (a truncated
or changed file, a missing file, an unreadable record).

A checkpoint from an incompatible config is refused by :func:`check_compatible`
with a message listing every field that differs.

Why not ``orbax.checkpoint.CheckpointManager`` (step folders, keep-N, JSON
items): it checks no file against a checksum, so a flipped byte restores
garbage or fails deep inside tensorstore instead of falling back to the
older intact checkpoint; and it skips, with only a log line, every save at a
step below its latest (``should_save``), so a run resumed from an older
intact checkpoint, after a damaged newer one, would write nothing until it
passed the damaged step. Orbax still writes and reads the arrays here
(``StandardCheckpointer``, atomic by its temporary-name-then-rename).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from dadac_jax.config import ADDED_FIELDS, RESUMABLE_FIELDS, config_differences
from dadac_jax.core import processes
from dadac_jax.runfiles import storage
from dadac_jax.core.errors import CheckpointError, ConfigError, IncompatibleCheckpoint

__all__ = [
    "save",
    "restore",
    "restore_part",
    "latest",
    "list_steps",
    "verify",
    "newest_intact",
    "DamagedCheckpoint",
    "check_compatible",
    "check_processes",
    "remove_unfinished",
    "checkpoint_bytes",
    "config_differences",
    "IncompatibleCheckpoint",
    "RESUMABLE_FIELDS",
    "ADDED_FIELDS",
]

_STEP = re.compile(r"^step_(\d+)$")


class DamagedCheckpoint(ValueError):
    """A checkpoint whose files do not match its record (the message says how)."""


def check_compatible(saved: dict, current: dict, path: str = "") -> None:
    """Raises :class:`IncompatibleCheckpoint` naming each differing field."""
    diffs = [f"{key}: checkpoint has {old!r}, this run has {new!r}"
             for key, old, new in config_differences(saved, current)]
    if diffs:
        raise IncompatibleCheckpoint(
            f"checkpoint {path} was written by another config; it differs in:\n  " + "\n  ".join(diffs))


def list_steps(directory: str | os.PathLike) -> list[int]:
    """Steps of the checkpoints in ``directory`` that have their record, ascending
    (not verified: see :func:`verify`)."""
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


def _file_digest(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _file_names(folder: Path) -> list[str]:
    """The paths of the files under ``folder``, relative to it, sorted ([] if no folder)."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def _files_record(folder: Path) -> dict:
    """``relative path -> {"size", "sha256"}`` for every file under ``folder``."""
    return {name: {"size": (folder / name).stat().st_size, "sha256": _file_digest(folder / name)}
            for name in _file_names(folder)}


def save(directory: str | os.PathLike, step: int, state: Any, meta: dict, keep: int = 2) -> Path:
    """Writes ``state`` (any pytree of arrays) and ``meta`` for ``step``.

    Blocks until written; the record with the files' checksums is written
    last. Then prunes: the checkpoint just written is always kept, with the
    newest ``keep - 1`` older ones; checkpoints of later steps (left by a run
    that was resumed from an earlier, intact one) and unfinished temporary
    folders are removed.

    Under ``jax.distributed`` every process calls it (the directory shared
    by all): each writes its own shards (orbax's multi-process save), and
    process 0, once every process has finished writing, checksums all of
    them into the record. So a checkpoint is complete only when every
    process's shards are, whichever process dies during the save.
    """

    d = Path(directory).absolute()
    step = int(step)
    target = d / f"step_{step}"
    record = d / f"step_{step}.json"
    if processes.is_primary():
        with storage.writing(f"checkpoint step {step}", target):
            d.mkdir(parents=True, exist_ok=True)
            record.unlink(missing_ok=True)  # from here until the new record lands, step_N is incomplete
            if target.exists():
                shutil.rmtree(target)
    processes.barrier(f"checkpoint {step}: cleared")
    try:
        with storage.writing(f"checkpoint step {step}", target), _writer_logs_quiet():
            checkpointer = ocp.StandardCheckpointer()
            try:
                checkpointer.save(target, _nonempty_leaves(state))
                checkpointer.wait_until_finished()
            finally:
                checkpointer.close()  # its writer threads end here, whatever happened
        processes.barrier(f"checkpoint {step}: every shard written")
        if processes.is_primary():
            files = _files_record(target)
            if not files:
                raise DamagedCheckpoint(f"the writer reported checkpoint step {step} saved, but "
                                        f"{target} holds no file")
            with storage.writing(f"the record of checkpoint step {step}", record):
                _write_json_atomic(record, dict(meta, step=step, files=files))
    except BaseException:
        if processes.is_primary():
            remove_unfinished(d, step)
        raise
    if processes.is_primary():
        _prune(d, step, keep)
    processes.barrier(f"checkpoint {step}: recorded")
    return target


@contextlib.contextmanager
def _writer_logs_quiet():
    """Orbax's writer threads log each storage failure of a save with its
    traceback (one per thread, also after the save has raised it), and
    echoes of it arrive once its event loop has closed (tensorstore's
    callbacks, asyncio's unretrieved tasks): the raised error is the report,
    so these are dropped (:func:`_drop_late_echoes`)."""
    _drop_late_echoes()
    yield


class _StorageEcho(logging.Filter):
    """A log record that reports a storage fault (orbax's threads, asyncio's
    "Task exception was never retrieved") or the closed loop after one."""

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        if record.exc_info and record.exc_info[1] is not None:
            text += f" {record.exc_info[1]}"
        return storage.fault_reason(Exception(text)) is None and "Event loop is closed" not in text


def _drop_late_echoes() -> None:
    """Installs, once per process, the filters of :func:`_writer_logs_quiet`:
    nothing else that asyncio logs, and no other unraisable error, is dropped."""
    if getattr(_drop_late_echoes, "installed", False):
        return
    _drop_late_echoes.installed = True
    for name in ("absl", "asyncio"):
        logging.getLogger(name).addFilter(_StorageEcho())
    warnings.filterwarnings("ignore", message=r"coroutine 'async_serialize", category=RuntimeWarning)
    previous = sys.unraisablehook

    def hook(unraisable):
        error = unraisable.exc_value
        if isinstance(error, RuntimeError) and str(error) == "Event loop is closed":
            return
        previous(unraisable)

    sys.unraisablehook = hook


def remove_unfinished(directory: str | os.PathLike, step: int) -> None:
    """Removes what a save of ``step`` that did not finish left behind: its
    temporary folders and record, and its data without a record. Older
    checkpoints are not touched."""
    d = Path(directory)
    if not d.is_dir():
        return
    name = f"step_{int(step)}"
    for p in d.iterdir():
        if p.name.startswith(name + ".") and (".tmp" in p.name or "orbax-checkpoint-tmp" in p.name):
            _remove_settled(p)
    if (d / name).is_dir() and not (d / f"{name}.json").is_file():
        _remove_settled(d / name)


def _remove_settled(path: Path, settle_s: float = 0.05, tries: int = 60) -> None:
    """Removes ``path`` and waits until it stays removed: the storage threads
    of a failed save (tensorstore's) may still be creating files in it for a
    moment after the save has raised, and a removal they race leaves the
    folder behind."""
    for _ in range(tries):
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
        time.sleep(settle_s)
        if not os.path.lexists(path):
            return


def checkpoint_bytes(state: Any) -> int:
    """The bytes a checkpoint of ``state`` (a pytree of arrays or shapes) takes
    on disk, at most: its arrays, orbax's metadata of each leaf (about 0.6 kB
    in three files) and its record, and the block each of its few dozen
    files rounds up to."""
    leaves = [x for x in jax.tree.leaves(state) if _size(x)]
    data = sum(_size(x) * np.dtype(x.dtype).itemsize for x in leaves)
    return int(data + 1024 * len(leaves) + 192 * 1024)


def check_processes(record: dict, processes: int, path: str = "") -> None:
    """Refuses (:class:`IncompatibleCheckpoint`) a resume by another number
    of processes than wrote the checkpoint (a record without the count was
    written by one)."""
    saved = record.get("processes", 1)
    if saved != processes:
        how = "as one process" if saved == 1 else f"as {saved} processes"
        raise IncompatibleCheckpoint(
            f"checkpoint {path} was written by {saved} process{'es' if saved != 1 else ''} and "
            f"this run has {processes}: a run resumes on as many processes as wrote its "
            f"checkpoints; resume it {how}")


def _prune(d: Path, step: int, keep: int) -> None:
    steps = list_steps(d)
    older = [s for s in steps if s < step]
    doomed = [s for s in steps if s > step] + (older[:-(keep - 1)] if keep > 1 else older)
    for old in doomed:
        (d / f"step_{old}.json").unlink(missing_ok=True)
        shutil.rmtree(d / f"step_{old}", ignore_errors=True)
    for p in d.iterdir():  # orbax's and our own temporaries from a save that was killed
        if ".tmp" in p.name or "orbax-checkpoint-tmp" in p.name:
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        elif _STEP.match(p.name) and p.is_dir() and not (d / f"{p.name}.json").exists():
            shutil.rmtree(p, ignore_errors=True)  # data without its record: never completed


def verify(directory: str | os.PathLike, step: int) -> dict:
    """Returns the record of checkpoint ``step`` after checking every file it
    lists (present, same size, same sha256) and that no file is missing from
    it; raises :class:`DamagedCheckpoint` saying what is wrong."""
    d = Path(directory)
    path = d / f"step_{int(step)}.json"
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DamagedCheckpoint(f"its record {path} is unreadable ({e})") from None
    files = record.get("files") if isinstance(record, dict) else None
    if not isinstance(files, dict) or not isinstance(record.get("config"), dict) \
            or record.get("step") != int(step):
        raise DamagedCheckpoint(f"its record {path} is not a checkpoint record of step {step} "
                                "(no file checksums, config or step)")
    folder = d / f"step_{int(step)}"
    on_disk = set(_file_names(folder))
    for name, want in sorted(files.items()):
        f = folder / name
        if name not in on_disk:
            raise DamagedCheckpoint(f"file {f} is missing")
        if not isinstance(want, dict) or f.stat().st_size != want.get("size"):
            raise DamagedCheckpoint(f"file {f} has {f.stat().st_size} bytes, the record says "
                                    f"{want.get('size') if isinstance(want, dict) else want!r} "
                                    "(truncated or replaced)")
        if _file_digest(f) != want.get("sha256"):
            raise DamagedCheckpoint(f"file {f} does not match its checksum (its bytes changed)")
    extra = sorted(on_disk - set(files))
    if extra:
        raise DamagedCheckpoint(f"file {folder / extra[0]} is not in the record")
    return record


def newest_intact(directory: str | os.PathLike) -> tuple[int, dict]:
    """``(step, record)`` of the newest checkpoint that :func:`verify` accepts.

    Each newer, damaged one is skipped with a warning naming it and the
    fault. Raises :class:`~dadac_jax.core.errors.CheckpointError` when none is
    intact (listing each fault) or there is none at all.
    """
    steps = list_steps(directory)
    if not steps:
        raise CheckpointError(f"no checkpoint in {directory}")
    faults = []
    for step in reversed(steps):
        try:
            return step, verify(directory, step)
        except DamagedCheckpoint as e:
            faults.append(f"step_{step}: {e}")
            warnings.warn(f"checkpoint {Path(directory) / f'step_{step}'} is damaged, skipped: {e}",
                          stacklevel=2)
    raise CheckpointError(f"no intact checkpoint in {directory}:\n  " + "\n  ".join(faults))


def restore(directory: str | os.PathLike, step: int, like: Any) -> Any:
    """Reads the state saved at ``step`` into the structure, shapes, dtypes and
    shardings of ``like`` (a pytree of arrays or ``jax.ShapeDtypeStruct``);
    a leaf without a sharding goes to ``jax.devices()[0]`` (whatever devices
    and processes wrote it)."""
    target = Path(directory).absolute() / f"step_{int(step)}"
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])

    def abstract(x):
        sharding = getattr(x, "sharding", None) or device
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


def restore_part(directory: str | os.PathLike, step: int, like: Any, select: Callable) -> Any:
    """Reads one part of the state saved at ``step`` and nothing else.

    ``like`` is the whole saved state's structure (shapes only is enough,
    e.g. from ``jax.eval_shape``); ``select(tree)`` picks the part from a
    tree of that structure (``lambda s: s.learner``). Only the part's arrays
    are read from disk (a policy without its replay), onto ``jax.devices()[0]``
    unless the part's leaves carry shardings.
    """
    target = Path(directory).absolute() / f"step_{int(step)}"
    leaves, treedef = jax.tree.flatten(like)
    index_tree = jax.tree.unflatten(treedef, list(range(len(leaves))))
    part_indices, part_def = jax.tree.flatten(select(index_tree))
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    wanted = {}
    for i in part_indices:
        x = leaves[i]
        if _size(x):
            wanted[_leaf_name(i)] = jax.ShapeDtypeStruct(
                x.shape, x.dtype, sharding=getattr(x, "sharding", None) or device)
    stored = {}
    if wanted:
        checkpointer = ocp.PyTreeCheckpointer()
        try:
            stored = checkpointer.restore(target, args=ocp.args.PyTreeRestore(
                item=wanted, restore_args=ocp.checkpoint_utils.construct_restore_args(wanted),
                partial_restore=True))
        finally:
            checkpointer.close()
    out = [stored[_leaf_name(i)] if _leaf_name(i) in wanted
           else jnp.zeros(leaves[i].shape, leaves[i].dtype) for i in part_indices]
    return jax.tree.unflatten(part_def, out)


def _size(x) -> int:
    return int(np.prod(x.shape, dtype=np.int64))


def _leaf_name(i: int) -> str:
    return f"leaf_{i:05d}"


def _nonempty_leaves(tree) -> dict:
    """The leaves of ``tree`` by flat index, without zero-size arrays (which
    orbax cannot store; MJX states have some). Restore refills them."""
    return {_leaf_name(i): x for i, x in enumerate(jax.tree.leaves(tree)) if _size(x)}
