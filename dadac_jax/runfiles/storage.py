"""Storage faults: a run's write that fails for lack of space or permission, said once.

The writers of a run (checkpoints, the record, ``metrics.jsonl``, the CSVs,
the curve, TensorBoard events, ``config.json``) run inside :func:`writing`,
which turns a storage fault, however the library below reports it (an
``OSError`` with its errno, or tensorstore's ``RESOURCE_EXHAUSTED`` and
``PERMISSION_DENIED`` texts), into one :class:`StorageFault` naming the file
and the reason. The trainer adds what a user needs to go on (the space free
and needed, the newest intact checkpoint) and raises
:class:`~dadac_jax.core.errors.StorageError`.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
from pathlib import Path
from typing import Iterator, Optional

__all__ = ["StorageFault", "writing", "fault_reason", "free_bytes", "format_bytes"]

#: errno -> how a message says it.
REASONS = {
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.ENOENT: "no such file or directory (the run directory was moved or deleted)",
    errno.ENOTDIR: "not a directory (the run directory was replaced)",
    errno.EIO: "input/output error",
}
#: Texts of the same faults as tensorstore (orbax's writer) reports them.
_TEXTS = (("No space left on device", errno.ENOSPC), ("Disk quota exceeded", errno.EDQUOT),
          ("Read-only file system", errno.EROFS), ("Permission denied", errno.EACCES),
          ("PERMISSION_DENIED", errno.EACCES), ("RESOURCE_EXHAUSTED", errno.ENOSPC))


class StorageFault(Exception):
    """A write of the run failed for a storage reason (see :func:`writing`)."""

    def __init__(self, what: str, path: str, reason: str, code: int):
        super().__init__(f"{what} could not be written to {path}: {reason}")
        self.what, self.path, self.reason, self.errno = what, str(path), reason, code


def fault_reason(error: BaseException) -> Optional[tuple[int, str]]:
    """``(errno, reason)`` when ``error`` (or an error it was raised from) is
    a storage fault, else None."""
    seen = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if isinstance(error, StorageFault):
            return error.errno, error.reason
        if isinstance(error, OSError) and error.errno in REASONS:
            return error.errno, REASONS[error.errno]
        text = str(error)
        for needle, code in _TEXTS:
            if needle in text:
                return code, REASONS[code]
        error = error.__cause__ or error.__context__
    return None


@contextlib.contextmanager
def writing(what: str, path: str | os.PathLike) -> Iterator[None]:
    """Runs a write of ``what`` at ``path``; a storage fault in it is raised as
    :class:`StorageFault` (other errors pass unchanged)."""
    try:
        yield
    except StorageFault:
        raise
    except Exception as e:
        found = fault_reason(e)
        if found is None:
            raise
        raise StorageFault(what, str(path), found[1], found[0]) from e


def free_bytes(path: str | os.PathLike) -> Optional[int]:
    """Bytes free to this user on the file system of ``path`` (its nearest
    existing parent), or None when there is none to ask."""
    p = Path(path).absolute()
    for candidate in (p, *p.parents):
        try:
            return shutil.disk_usage(candidate).free
        except OSError:
            continue
    return None


def format_bytes(n: Optional[int]) -> str:
    if n is None:
        return "unknown"
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n} bytes"
