"""A run's disk space: the refusal of a run whose checkpoint cannot fit, the
early warning before a save that would not, and the one message of a fault.

A checkpoint's size is known from the training state's shapes
(:func:`~dadac_jax.runfiles.checkpoint.checkpoint_bytes`); a save needs that
much free while the older checkpoints it keeps are still on disk (they are
pruned only once the new one has landed).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Optional

from dadac_jax.core.errors import StorageError, option
from dadac_jax.runfiles import checkpoint as ckpt_lib
from dadac_jax.runfiles.storage import StorageFault, format_bytes, free_bytes

__all__ = ["check_space", "SpaceWatch", "storage_error", "newest_intact_step"]


def newest_intact_step(ckpt_dir: Optional[str]) -> Optional[int]:
    """The step of the newest checkpoint that verifies (None: there is none)."""
    if not ckpt_dir or not Path(ckpt_dir).is_dir():
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a damaged newer one is only skipped here
            return ckpt_lib.newest_intact(ckpt_dir)[0]
    except Exception:
        return None


def _go_on(run_dir: Optional[str], step: Optional[int], ckpt_dir: Optional[str]) -> str:
    """What the user can do next, from what is on disk."""
    if not run_dir:
        return "free space and start again"
    if not Path(run_dir).is_dir():
        return f"the run directory {run_dir} is gone, with its checkpoints: start the run again"
    if step is None:
        return (f"no checkpoint of this run is intact, so it starts again: free space, then "
                f"{option('overwrite', 'True')}")
    return (f"the newest intact checkpoint is step {step} ({Path(ckpt_dir) / f'step_{step}'}); "
            f"free space, then continue with {option('resume', 'True', str(run_dir))}")


def storage_error(fault: StorageFault, run_dir: Optional[str], ckpt_dir: Optional[str],
                  needed: Optional[int]) -> StorageError:
    """The :class:`~dadac_jax.core.errors.StorageError` of ``fault``: what failed,
    where, the space free and needed, the newest intact checkpoint and how to go on."""
    free = free_bytes(fault.path)
    need = needed if fault.what.startswith(("checkpoint", "the record")) else None
    figures = f"{format_bytes(free)} free there"
    if need is not None:
        figures += f", a checkpoint needs {format_bytes(need)}"
    step = newest_intact_step(ckpt_dir)
    return StorageError(
        f"{fault.what} could not be written to {fault.path}: {fault.reason} ({figures}); "
        f"{_go_on(run_dir, step, ckpt_dir)}",
        what=fault.what, path=fault.path, reason=fault.reason, free_bytes=free,
        needed_bytes=need, checkpoint_step=step, run_dir=run_dir)


def check_space(ckpt_dir: str, needed: int, run_dir: str, resume: bool) -> None:
    """Refuses a run whose next checkpoint (``needed`` bytes) cannot fit on the
    file system of ``ckpt_dir`` now: a fresh run before it writes anything,
    a resumed one before it changes anything."""
    free = free_bytes(ckpt_dir)
    if free is None or free >= needed:
        return
    what = "the resumed run's next checkpoint" if resume else "the run's first checkpoint"
    step = newest_intact_step(ckpt_dir) if resume else None
    then = (f"free space, then resume again; the run is unchanged (newest intact checkpoint: "
            f"step {step})" if resume else f"free space, or choose another {option('out')}")
    raise StorageError(
        f"{what} needs {format_bytes(needed)} and the file system of {ckpt_dir} has "
        f"{format_bytes(free)} free: {then}",
        what=what, path=str(ckpt_dir), reason="not enough free space", free_bytes=free,
        needed_bytes=needed, checkpoint_step=step, run_dir=run_dir)


class SpaceWatch:
    """Warns once, as soon as it sees it, that the next checkpoint may not fit."""

    def __init__(self, ckpt_dir: Optional[str], needed: int):
        self.ckpt_dir, self.needed, self.warned = ckpt_dir, needed, False

    def check(self, next_save: Optional[int]) -> None:
        if self.warned or not self.ckpt_dir or next_save is None:
            return
        free = free_bytes(self.ckpt_dir)
        if free is not None and free < self.needed:
            self.warned = True
            warnings.warn(f"the checkpoint at step {next_save} needs {format_bytes(self.needed)} "
                          f"and {self.ckpt_dir} has {format_bytes(free)} free: free space before "
                          "then, or that save stops the run", stacklevel=2)
