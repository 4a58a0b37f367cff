"""The errors a training run reports to its caller, and what each means.

Every error here is raised before anything is compiled (:class:`ConfigError`
and its kinds), or leaves the run directory resumable (:class:`TrainingInterrupted`,
:class:`NonFiniteError`, :class:`StorageError`). ``experiments.run`` maps them
to exit codes: 2 for a :class:`ConfigError`, 3 for a :class:`NonFiniteError`,
4 for a :class:`StorageError`, 130 / 143 for an interrupt by SIGINT / SIGTERM.
"""

from __future__ import annotations

import re
from typing import Callable, Optional

__all__ = [
    "option",
    "render",
    "api_name",
    "ConfigError",
    "MemoryLimitError",
    "RunDirectoryError",
    "CheckpointError",
    "IncompatibleCheckpoint",
    "TrainingInterrupted",
    "NonFiniteError",
    "StorageError",
]


_OPTION = re.compile(r"<<([A-Za-z_.]+)\|([^|>]*)\|([^|>]*)>>")


def option(name: str, api_value: str = "", cli_value: str = "") -> str:
    """A placeholder, in an error message, for the option that fixes it:
    ``name`` is a config field or a :func:`~dadac_jax.training.trainer.train` argument
    (``total_steps``, ``resume``). The library renders it as ``name`` or
    ``name=api_value`` (:func:`api_name`); a command line renders it as its
    own flag, followed by ``cli_value`` (``--resume DIR``). So the library's
    messages never name a flag, and the command line's name no field."""
    return f"<<{name}|{api_value}|{cli_value}>>"


def api_name(name: str, api_value: str, cli_value: str) -> str:
    """How the library names an option: ``name`` or ``name=value``."""
    return f"{name}={api_value}" if api_value else name


def render(message: str, name_of: Callable[[str, str, str], str] = api_name) -> str:
    """``message`` with each :func:`option` placeholder named by ``name_of``."""
    return _OPTION.sub(lambda m: name_of(m.group(1), m.group(2), m.group(3)), message)


class _Rendered:
    """An error whose message may hold :func:`option` placeholders: ``str()``
    names them as the library does; ``render(e.args[0], ...)`` otherwise."""

    def __str__(self) -> str:
        return render(super().__str__())


class ConfigError(_Rendered, ValueError):
    """A config, flag or run directory that cannot work, found before compiling."""


class MemoryLimitError(ConfigError, MemoryError):
    """The run's arrays would not fit in this machine's memory (the message has the figures)."""


class RunDirectoryError(ConfigError):
    """The run directory cannot be used as asked: it holds another run, another
    process is writing to it, or it cannot be created."""


class CheckpointError(ConfigError):
    """No intact checkpoint to resume from (the message lists what is wrong with each)."""


class IncompatibleCheckpoint(ConfigError):
    """The checkpoint was written by a config, or a process count, this run cannot continue."""


class TrainingInterrupted(_Rendered, KeyboardInterrupt):
    """SIGINT or SIGTERM stopped training after saving the last completed chunk.

    Attributes: ``signum``, ``step`` (the step saved, or None when no run
    directory was given) and ``run_dir``. ``exit_code`` is 128 + ``signum``.
    """

    def __init__(self, message: str, signum: int, step: Optional[int], run_dir: Optional[str]):
        super().__init__(message)
        self.signum, self.step, self.run_dir = signum, step, run_dir

    @property
    def exit_code(self) -> int:
        return 128 + int(self.signum)


class NonFiniteError(FloatingPointError):
    """A seed's losses or parameters became NaN or infinite; training stopped.

    Attributes: ``seed`` (index in the run's seed axis), ``step`` (env steps
    when it was found), ``quantity`` (the loss or parameter group) and
    ``checkpoint_step`` (the newest finite checkpoint kept, or None).
    """

    def __init__(self, message: str, seed: int, step: int, quantity: str,
                 checkpoint_step: Optional[int]):
        super().__init__(message)
        self.seed, self.step, self.quantity = seed, step, quantity
        self.checkpoint_step = checkpoint_step


class StorageError(_Rendered, OSError):
    """A file of the run could not be written or read: its file system is full,
    read-only, or the run directory is gone. Training stopped; what is on disk
    is intact (the message names the newest intact checkpoint and how to go on).

    Attributes: ``what`` (the file's role: ``"checkpoint step 3000"``,
    ``"metrics.jsonl"``), ``path``, ``reason`` (``"no space left on device"``),
    ``free_bytes`` / ``needed_bytes`` (None where unknown), ``checkpoint_step``
    (the newest intact checkpoint, or None) and ``run_dir``.
    """

    exit_code = 4

    def __init__(self, message: str, *, what: str, path: str, reason: str,
                 free_bytes: Optional[int] = None, needed_bytes: Optional[int] = None,
                 checkpoint_step: Optional[int] = None, run_dir: Optional[str] = None):
        super().__init__(message)
        self.what, self.path, self.reason = what, path, reason
        self.free_bytes, self.needed_bytes = free_bytes, needed_bytes
        self.checkpoint_step, self.run_dir = checkpoint_step, run_dir
