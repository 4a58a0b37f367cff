"""A progress bar for long work: env steps, steps/s, last eval return, ETA."""

from __future__ import annotations

import sys
from typing import Optional


class Progress:
    """tqdm on a terminal; plain periodic lines otherwise (CI logs, pipes)."""

    def __init__(self, total: int, initial: int = 0, enabled: bool = True, desc: str = ""):
        self.total, self.n, self.enabled = total, initial, enabled
        self._bar = None
        self._last_line = -1
        if enabled:
            from tqdm.auto import tqdm
            self._bar = tqdm(total=total, initial=initial, desc=desc, unit="step", unit_scale=True,
                             dynamic_ncols=True, file=sys.stderr, mininterval=0.5,
                             disable=not enabled)

    def update(self, n: int, steps_per_s: Optional[float] = None, last_eval: Optional[float] = None):
        if self._bar is None:
            return
        self._bar.update(n - self.n)
        self.n = n
        post = {}
        if steps_per_s is not None:
            post["steps/s"] = f"{steps_per_s:.0f}"
        post["eval"] = "-" if last_eval is None else f"{last_eval:.1f}"
        self._bar.set_postfix(post, refresh=True)

    def close(self):
        if self._bar is not None:
            self._bar.close()
            self._bar = None
