"""Progress of a training run: one rate, the last evaluation, a truthful ETA.

Warm-up steps make no update, so they run many times faster than learning
steps: an ETA from the average rate so far is far off while warm-up
dominates it. :class:`Throughput` measures the two phases
apart (chunks that straddle the switch count in neither) and the host's
evaluations and checkpoints beside them, and predicts the rest from each.
"""

from __future__ import annotations

import sys
from typing import Optional

__all__ = ["Throughput", "Progress", "phase", "format_seconds"]


def phase(start: int, end: int, warmup_steps: int) -> str:
    """``"warmup"``, ``"learning"`` or ``"mixed"`` for the env steps ``start .. end``."""
    if end <= warmup_steps:
        return "warmup"
    return "learning" if start >= warmup_steps else "mixed"


def format_seconds(seconds: Optional[float]) -> str:
    if seconds is None:
        return "?"
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Throughput:
    """Rates of the warm-up and learning phases and the time of host work.

    ``add_chunk(start, end, seconds)`` records one chunk's env steps (per
    seed) and the seconds it took; ``add_host(kind, seconds)`` an evaluation
    or checkpoint. The first of each host kind is the slowest (it compiles
    or allocates), so once a second one is seen the first is left out.
    """

    def __init__(self, warmup_steps: int, total_steps: int):
        self.warmup_steps, self.total_steps = int(warmup_steps), int(total_steps)
        self._steps = {"warmup": 0, "learning": 0}
        self._seconds = {"warmup": 0.0, "learning": 0.0}
        self._host: dict[str, list[float]] = {}

    def add_chunk(self, start: int, end: int, seconds: float) -> str:
        which = phase(start, end, self.warmup_steps)
        if which != "mixed" and seconds > 0:
            self._steps[which] += end - start
            self._seconds[which] += seconds
        return which

    def add_host(self, kind: str, seconds: float) -> None:
        self._host.setdefault(kind, []).append(float(seconds))

    def rate(self, which: str) -> Optional[float]:
        """Env steps per second (per seed) of ``"warmup"`` or ``"learning"``; None unmeasured."""
        return self._steps[which] / self._seconds[which] if self._seconds[which] > 0 else None

    def host_seconds(self, kind: str) -> Optional[float]:
        times = self._host.get(kind)
        if not times:
            return None
        times = times[1:] if len(times) > 1 else times
        return sum(times) / len(times)

    def eta(self, step: int, host_remaining: Optional[dict] = None) -> Optional[float]:
        """Seconds to ``total_steps`` from ``step``: each phase's remaining
        steps at its own rate, plus ``host_remaining[kind]`` more of each
        host kind at its measured time. None while a phase that remains has
        no rate yet."""
        remaining_warmup = max(0, min(self.warmup_steps, self.total_steps) - step)
        remaining_learning = max(0, self.total_steps - max(step, self.warmup_steps))
        total = 0.0
        for which, left in (("warmup", remaining_warmup), ("learning", remaining_learning)):
            if left:
                rate = self.rate(which)
                if rate is None:
                    return None
                total += left / rate
        for kind, count in (host_remaining or {}).items():
            per = self.host_seconds(kind)
            if count and per is not None:
                total += count * per
        return total


class Progress:
    """A tqdm bar on a terminal (plain periodic lines otherwise): env steps,
    the current phase's rate, the last evaluation and the ETA."""

    def __init__(self, total: int, initial: int = 0, enabled: bool = True, desc: str = ""):
        self.total, self.n, self.enabled = total, initial, enabled
        self._bar = None
        if enabled:
            from tqdm.auto import tqdm
            self._bar = tqdm(total=total, initial=initial, desc=desc, unit="step", unit_scale=True,
                             dynamic_ncols=True, file=sys.stderr, mininterval=0.5,
                             bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} "
                                        "[{elapsed}{postfix}]")

    def update(self, n: int, which: str = "", steps_per_s: Optional[float] = None,
               last_eval: Optional[float] = None, eta: Optional[float] = None):
        if self._bar is None:
            return
        rate = "-" if steps_per_s is None else f"{steps_per_s:.0f}"
        post = f"{which} {rate} steps/s" if which else f"{rate} steps/s"
        post += ", eval " + ("-" if last_eval is None else f"{last_eval:.1f}")
        post += f", ETA {format_seconds(eta)}"
        self._bar.set_postfix_str(post, refresh=False)
        self._bar.update(n - self.n)  # redraws (at most every 0.5 s), postfix included
        self.n = n

    def close(self):
        if self._bar is not None:
            self._bar.close()
            self._bar = None
