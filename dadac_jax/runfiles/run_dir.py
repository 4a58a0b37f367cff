"""One run per directory: a lock the OS releases, and no run written over another.

:func:`open_run_dir` is what a training run does with its directory before
compiling anything:

* checks the path (an existing file, a name longer than the file system
  allows) and creates the directory;
* takes an exclusive ``fcntl.flock`` on ``.lock`` inside it, holding this
  process's id; a second process on the same directory is refused with that
  id. The OS drops the lock when the process dies, however it dies
  (``kill -9`` included), so a stale lock never blocks a later run; a file
  system without locks is refused, naming it;
* refuses a fresh run into a directory that already holds a run (its config,
  logs or checkpoints) unless ``overwrite``, which first removes the files a
  run writes (:data:`RUN_FILES`) and nothing else.
"""

from __future__ import annotations

import errno
import fcntl
import os
import shutil
from pathlib import Path

from dadac_jax.core.errors import RunDirectoryError, option
from dadac_jax.runfiles.storage import writing

__all__ = ["RunDir", "open_run_dir", "RUN_FILES", "holds_run"]

#: What a training run writes into its directory (``--overwrite`` removes these).
RUN_FILES = ("config.json", "metrics.jsonl", "train.csv", "eval.csv", "curve.png", "summary.md",
             "tb", "checkpoints")
#: The files whose presence means the directory holds a run.
_RUN_MARKERS = ("config.json", "metrics.jsonl", "train.csv", "eval.csv", "checkpoints")
LOCK_NAME = ".lock"


def holds_run(path: str | os.PathLike) -> list[str]:
    """The run files present in ``path`` (empty: no run there)."""
    p = Path(path)
    return [name for name in _RUN_MARKERS if (p / name).exists()]


def _check_path(path: Path) -> None:
    for part in path.parts:
        if len(os.fsencode(part)) > 255:
            raise RunDirectoryError(f"run directory name {part[:40]!r}... is {len(os.fsencode(part))} "
                                    "bytes long; file names are limited to 255")
    if path.exists() and not path.is_dir():
        raise RunDirectoryError(f"run directory {str(path)!r} is an existing file, not a directory")


class RunDir:
    """An open, locked run directory (from :func:`open_run_dir`); ``close()`` unlocks."""

    def __init__(self, path: Path, fd: int, created: bool):
        self.path, self._fd, self.created = path, fd, created

    def close(self, remove_if_unused: bool = False) -> None:
        """Releases the lock; ``remove_if_unused`` also removes a directory this
        run created when nothing but the lock file is in it (a run refused
        before it wrote anything leaves no trace)."""
        if self._fd is None:
            return
        if remove_if_unused and self.created and self.path.is_dir() and \
                [p.name for p in self.path.iterdir()] == [LOCK_NAME]:
            (self.path / LOCK_NAME).unlink(missing_ok=True)
            self.path.rmdir()
        os.close(self._fd)  # closing the descriptor drops the flock
        self._fd = None


#: flock's errors on a file system that has no locks.
NO_LOCKS = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL)


def _lock(path: Path) -> int:
    with writing("the lock file", path / LOCK_NAME):
        fd = os.open(path / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        if e.errno in NO_LOCKS:
            os.close(fd)
            raise RunDirectoryError(
                f"the file system of run directory {str(path)!r} has no file locks (flock: "
                f"{e.strerror}), so a second process on it could not be refused: choose a run "
                f"directory on a file system with locks (a local disk, or NFS with locking) as "
                f"{option('out')}") from None
        if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            os.close(fd)
            raise
        holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise RunDirectoryError(f"run directory {str(path)!r} is in use by process {holder} "
                                "(another training run is writing to it); wait for it to end "
                                f"or choose another {option('out')}") from None
    return fd


def _record_holder(fd: int, path: Path) -> None:
    with writing("the lock file", path / LOCK_NAME):
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)


def open_run_dir(path: str | os.PathLike, resume: bool = False,
                 overwrite: bool = False) -> RunDir:
    """Creates and locks ``path`` for one run.

    A fresh run (``resume=False``) into a directory that holds a run is
    refused, naming ``resume`` and ``overwrite``, unless ``overwrite``
    (the old run's files are removed once the lock is held). Raises
    :class:`~dadac_jax.core.errors.RunDirectoryError`.
    """
    if resume and overwrite:
        raise RunDirectoryError(f"{option('resume')} continues the run in the directory and "
                                f"{option('overwrite')} "
                                "deletes it: give one of them")
    p = Path(path)
    _check_path(p)
    created = not p.exists()
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunDirectoryError(f"cannot create run directory {str(p)!r}: {e.strerror}") from None
    fd = _lock(p)
    run = RunDir(p, fd, created)
    try:
        present = holds_run(p)
        if present and not resume:
            if not overwrite:
                raise RunDirectoryError(
                    f"run directory {str(p)!r} already holds a run ({', '.join(present)}); "
                    f"continue it with {option('resume', 'True', str(p))}, start it again with "
                    f"{option('overwrite', 'True')} (deletes the old run), or choose another "
                    f"{option('out')}")
            for name in RUN_FILES:
                target = p / name
                if target.is_dir():
                    shutil.rmtree(target)
                else:
                    target.unlink(missing_ok=True)
    except BaseException:
        run.close(remove_if_unused=True)
        raise
    _record_holder(fd, p)  # only once the run is accepted: a refused start changes no file
    return run

