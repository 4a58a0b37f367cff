"""Per-sensor delays: observation components split into named groups, each
behind a delay of its own.

A :class:`SensorGroup` names a half-open range ``start:stop`` of the
observation vector (Python slice semantics) and the delay of its packets.
The spec on the command line is ``NAME=START:STOP=DELAY``, ``DELAY`` any
delay spec (``camera=0:3=fixed:4``, ``imu=3:9=ms:uniform:5:15@20``). The
components in no group travel with the observation channel itself, which
also carries the reward and the episode flags.

Checked here, each refusal naming the value: a name that is not an
identifier or is given twice, a range that is empty, negative or overlaps
another group's, and (given the observation size) a range past the end.
"""

from __future__ import annotations

import re
from typing import NamedTuple, Optional, Sequence

from .distributions import DelayDistribution
from .specs import resolve

__all__ = ["SensorGroup", "parse_sensor_group", "sensor_groups", "check_sensor_range"]

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
SPEC_FORM = "NAME=START:STOP=DELAY"


class SensorGroup(NamedTuple):
    """Observation components ``start:stop`` (half-open), delayed by ``delay``."""

    name: str
    start: int
    stop: int
    delay: DelayDistribution

    @property
    def size(self) -> int:
        return self.stop - self.start

    @property
    def spec(self) -> str:
        """The command line's form, with the delay's name."""
        return f"{self.name}={self.start}:{self.stop}={self.delay.name}"


def _index(text: str, what: str, spec: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"sensor group {spec!r}: its {what} {text!r} is not an integer") from None
    if value < 0:
        raise ValueError(f"sensor group {spec!r}: its {what} {value} is negative")
    return value


def parse_sensor_group(spec) -> SensorGroup:
    """A :class:`SensorGroup` from ``NAME=START:STOP=DELAY``, a tuple
    ``(name, start, stop, delay)`` (``delay`` anything
    :func:`dadac_jax.core.delays.resolve` takes) or a group."""
    if isinstance(spec, SensorGroup):
        return spec
    if isinstance(spec, str):
        parts = spec.strip().split("=", 2)
        if len(parts) != 3 or ":" not in parts[1]:
            raise ValueError(f"sensor group {spec!r} is not {SPEC_FORM} (for example "
                             "camera=0:3=fixed:4)")
        name, span, delay = parts
        start_text, _, stop_text = span.partition(":")
        start, stop = _index(start_text, "start", spec), _index(stop_text, "stop", spec)
    elif isinstance(spec, (tuple, list)) and len(spec) == 4:
        name, start, stop, delay = spec
        for what, value in (("start", start), ("stop", stop)):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"sensor group {spec!r}: its {what} {value!r} is not an integer")
            if value < 0:
                raise ValueError(f"sensor group {spec!r}: its {what} {value} is negative")
    else:
        raise ValueError(f"a sensor group is {SPEC_FORM} or (name, start, stop, delay), got "
                         f"{spec!r}")
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"sensor group {spec!r}: its name {name!r} is not an identifier "
                         "(letters, digits, _)")
    if stop <= start:
        raise ValueError(f"sensor group {spec!r}: the range {start}:{stop} is empty (START:STOP "
                         "is half-open, START < STOP)")
    try:
        dist = resolve(delay.strip() if isinstance(delay, str) else delay)
    except (TypeError, ValueError) as e:
        raise type(e)(f"sensor group {name!r}: {e.args[0] if e.args else e}") from e
    return SensorGroup(name, int(start), int(stop), dist)


def sensor_groups(specs: Optional[Sequence], obs_size: Optional[int] = None) -> tuple:
    """The groups of ``specs`` (each as :func:`parse_sensor_group` takes),
    ordered by their start; refused: a name given twice, overlapping ranges
    and, with ``obs_size``, a range past the observation's end."""
    groups = tuple(sorted((parse_sensor_group(s) for s in specs or ()), key=lambda g: g.start))
    names = [g.name for g in groups]
    for name in names:
        if names.count(name) > 1:
            raise ValueError(f"sensor group {name!r} is given twice")
    for a, b in zip(groups, groups[1:]):
        if b.start < a.stop:
            raise ValueError(f"sensor groups {a.name!r} ({a.start}:{a.stop}) and {b.name!r} "
                             f"({b.start}:{b.stop}) overlap: each observation component belongs "
                             "to one group at most")
    if obs_size is not None:
        check_sensor_range(groups, obs_size)
    return groups


def check_sensor_range(groups: Sequence[SensorGroup], obs_size: int) -> None:
    """Every group within an observation of ``obs_size`` components."""
    for g in groups:
        if g.stop > obs_size:
            raise ValueError(f"sensor group {g.name!r} ({g.start}:{g.stop}) is out of range: the "
                             f"observation has {obs_size} components (0:{obs_size})")
