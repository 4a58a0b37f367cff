"""Config fields that say what a command line needs to offer them.

A config dataclass declares each field with :func:`config_field` (its help
text, option name, choices, what None means); :func:`options_of` lists the
fields of a dataclass that a flag sets, as :class:`CliOption` rows.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, NamedTuple, Optional

__all__ = ["config_field", "CliOption", "options_of"]


def config_field(default, help: str, *, cli_name: Optional[str] = None, choices=None, kind: str = "",
            none_means: Optional[str] = None, cli: bool = True, factory: bool = False):
    """A config field with what a command line needs to offer it: ``help``,
    its option name ``cli_name`` (default: the field's name with dashes),
    ``choices``, a ``kind`` of
    value beyond its type (``"delay"``: a delay spec, ``none`` for None),
    what None means (``none_means``), or ``cli=False`` for a field no flag
    sets. ``experiments.run`` builds its flags from these (:func:`options_of`)."""
    metadata = {"help": help, "cli_name": cli_name, "choices": choices, "kind": kind,
                "none_means": none_means, "cli": cli}
    if factory:
        return dataclasses.field(default_factory=default, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


class CliOption(NamedTuple):
    """A config field offered on the command line (:func:`cli_options`)."""

    path: str           # "total_steps", "learner.batch_size"
    name: str           # the option's name on a command line: "steps", "batch-size"
    type: Any           # the field's type (int, float, str, bool, Optional[int], Tuple[int, ...])
    help: str
    choices: Any
    kind: str
    none_means: Optional[str]


def options_of(cls, prefix: str = "") -> list[CliOption]:
    """The fields of the dataclass ``cls`` that a flag sets, in field order
    (``prefix`` + the field's name as each row's ``path``)."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        m = f.metadata
        if not m or not m.get("cli", True):
            continue
        name = m.get("cli_name") or f.name.replace("_", "-")
        out.append(CliOption(prefix + f.name, name, hints[f.name], m["help"], m.get("choices"),
                             m.get("kind", ""), m.get("none_means")))
    return out
