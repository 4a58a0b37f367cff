"""SIGINT and SIGTERM as a request to stop at a safe point, not an exception anywhere.

Python turns Ctrl-C into a ``KeyboardInterrupt`` raised at whatever line runs
when it arrives: in the middle of writing a checkpoint, or after the next
chunk was dispatched and the last completed state is no longer in hand.
Inside :class:`StopSignals` both signals only record that a stop was asked
for; the training loop looks at :attr:`StopSignals.signum` where stopping is
safe (between chunks, and while it waits for one), saves and leaves. A second
signal while that happens is reported and otherwise ignored, so it cannot
corrupt the checkpoint being written (``kill -9`` still ends the process; an
atomic checkpoint survives that too).

Handlers can only be installed from the main thread; elsewhere (a training run
in a worker thread) the context does nothing and signals behave as usual.
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import Optional

__all__ = ["StopSignals"]

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignals:
    """Context manager recording the first SIGINT / SIGTERM in :attr:`signum`."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.signum: Optional[int] = None
        self._previous: dict = {}

    def _handle(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if self.signum is None:
            self.signum = signum
            print(f"\n{name} received: stopping after saving the last completed chunk ...",
                  file=sys.stderr, flush=True)
        else:
            print(f"\n{name} received again: still saving, please wait (the checkpoint is written "
                  "atomically)", file=sys.stderr, flush=True)

    def __enter__(self) -> "StopSignals":
        if self.enabled and threading.current_thread() is threading.main_thread():
            for s in _SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}
