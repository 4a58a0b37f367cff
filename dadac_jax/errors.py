"""The errors a training run reports to its caller, and what each means.

Every error here is raised before anything is compiled (:class:`ConfigError`
and its kinds), or leaves the run directory resumable (:class:`TrainingInterrupted`,
:class:`NonFiniteError`). ``experiments.run`` maps them to exit codes:
2 for a :class:`ConfigError`, 3 for a :class:`NonFiniteError`, 130 / 143 for
an interrupt by SIGINT / SIGTERM.
"""

from __future__ import annotations

from typing import Optional

__all__ = [
    "ConfigError",
    "MemoryLimitError",
    "RunDirectoryError",
    "CheckpointError",
    "TrainingInterrupted",
    "NonFiniteError",
]


class ConfigError(ValueError):
    """A config, flag or run directory that cannot work, found before compiling."""


class MemoryLimitError(ConfigError, MemoryError):
    """The run's arrays would not fit in this machine's memory (the message has the figures)."""


class RunDirectoryError(ConfigError):
    """The run directory cannot be used as asked: it holds another run, another
    process is writing to it, or it cannot be created."""


class CheckpointError(ConfigError):
    """No intact checkpoint to resume from (the message lists what is wrong with each)."""


class TrainingInterrupted(KeyboardInterrupt):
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
