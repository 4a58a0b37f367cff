"""The delays' names and spec strings: the presets, the spec forms
(:data:`FORMS`), :func:`get` and :func:`resolve`, and the Markov channel's
constructor (re-exported by :mod:`dadac_jax.core.delays`)."""

from __future__ import annotations

from typing import Optional, Sequence, Union

import numpy as np

from dadac_jax.core.errors import ConfigError, option

from .distributions import (DelayDistribution, MarkovDelay, fixed, from_pmf, markov_of,
                            stochastic_matrix, uniform)
from .milliseconds import from_milliseconds

__all__ = ["markov", "get", "resolve", "names", "PRESETS", "FORMS", "DelayLike"]

# Probabilities for delay 1, 2, ... (delay 0 has probability 0 in all three).
_GAMMA = (0.40438, 0.29753, 0.16418, 0.08053, 0.03703, 0.01635)
_DOUBLE_GAUSSIAN = (
    0.03982, 0.12356, 0.15381, 0.13144, 0.10588,
    0.13168, 0.15682, 0.11015, 0.04098, 0.00586,
)


def _spec_number(x: float) -> str:
    return repr(float(x)).rstrip("0").rstrip(".") if "e" not in repr(float(x)) else repr(float(x))


def markov(states: Sequence, transition, name: Optional[str] = None) -> MarkovDelay:
    """A :class:`MarkovDelay`: ``states[i]``, the delay of link state ``i``
    (anything :func:`resolve` takes but another Markov channel), and
    ``transition``, the row-stochastic ``S x S`` matrix of the link state.

    Refused with the value named: fewer than one state, a state's PMF that
    :func:`from_pmf` refuses, a matrix of the wrong shape, with a negative
    entry or a row that does not sum to 1, and a chain with more than one
    stationary distribution. ``name`` defaults to the spec :func:`get`
    parses back to the same channel (``markov:S1/S2@p11,p12/p21,p22``).
    """
    if isinstance(states, (str, DelayDistribution)) or not isinstance(states, Sequence) \
            or len(states) < 1:
        raise ValueError(f"markov delay needs a sequence of one delay per link state, got {states!r}")
    dists = []
    for i, state in enumerate(states):
        try:
            dist = resolve(state)
        except (TypeError, ValueError) as e:
            raise ValueError(f"markov delay: link state {i} ({state!r}) is not a delay: {e}") from e
        if isinstance(dist, MarkovDelay):
            raise ValueError(f"markov delay: link state {i} ({state!r}) is itself a Markov channel")
        dists.append(dist)
    if name is None:
        p = stochastic_matrix(transition, len(dists))
        name = "markov:" + "/".join(_state_spec(d) for d in dists) + "@" + "/".join(
            ",".join(_spec_number(x) for x in row) for row in p)
    return markov_of(dists, transition, name)


def _state_spec(d: DelayDistribution) -> str:
    """A spec :func:`get` parses back to ``d`` (its name when it does)."""
    try:
        if get(d.name) == d:
            return d.name
    except ValueError:
        pass
    return "pmf:" + ",".join(_spec_number(x) for x in np.asarray(d.pmf, np.float64))


def _parse_markov(rest: str) -> MarkovDelay:
    """``S1/S2/..@ROW1/ROW2/..`` (the spec after ``markov:``)."""
    states, sep, rows = rest.rpartition("@")  # (a state in milliseconds has an @ of its own)
    if not sep or not states or not rows:
        raise ValueError("a Markov delay is markov:STATE1/STATE2@P11,P12/P21,P22 (one delay per "
                         "link state, then the transition matrix's rows)")
    try:
        matrix = [[float(x) for x in row.split(",")] for row in rows.split("/")]
    except ValueError:
        raise ValueError(f"the transition matrix {rows!r} must be rows of numbers, the rows "
                         "separated by '/', the entries by ','") from None
    if any(len(row) != len(matrix[0]) for row in matrix):
        raise ValueError(f"the transition matrix {rows!r} has rows of different lengths")
    return markov([get(state) for state in states.split("/")], matrix)


def _parse_milliseconds(rest: str) -> DelayDistribution:
    """``DIST@PERIOD`` (the spec after ``ms:``)."""
    dist, sep, period = rest.rpartition("@")
    if not sep:
        raise ConfigError(f"ms:{rest} needs the control period: ms:{rest}@PERIOD (PERIOD ms "
                          f"per agent step), or give it once with {option('control_period_ms')}")
    try:
        period_ms = float(period)
    except ValueError:
        raise ValueError(f"ms:{rest}: the control period {period!r} is not a number of "
                         "milliseconds") from None
    return from_milliseconds(dist, period_ms)


def _parse_pmf(rest: str) -> DelayDistribution:
    try:
        probs = [float(x) for x in rest.split(",")]
    except ValueError:
        raise ValueError(f"pmf:P0,P1,... takes numbers, got {rest!r}") from None
    return from_pmf(probs, name="pmf:" + rest)


def _with_zero(tail: Sequence[float]) -> np.ndarray:
    return np.concatenate([[0.0], np.asarray(tail, np.float64)])


#: The paper's named distributions (index = delay).
PRESETS = {
    "gamma": lambda: from_pmf(_with_zero(_GAMMA), name="gamma"),
    "double_gaussian": lambda: from_pmf(_with_zero(_DOUBLE_GAUSSIAN), name="double_gaussian"),
    "uniform": lambda: from_pmf(_with_zero(np.full(9, 1.0 / 9.0)), name="uniform"),
    "none": lambda: fixed(0),
    # Markov channels (agent steps): a good link, rarely congested; a link
    # that alternates between long good and long congested spells; a
    # mostly good link with short bursts of long delays.
    "good_link": lambda: markov(["uniform:1:2", "uniform:3:5"], [[0.98, 0.02], [0.3, 0.7]],
                                name="good_link"),
    "congested_link": lambda: markov(["uniform:1:3", "uniform:4:9"], [[0.95, 0.05], [0.05, 0.95]],
                                     name="congested_link"),
    "bursty_link": lambda: markov(["fixed:1", "uniform:5:9"], [[0.95, 0.05], [0.25, 0.75]],
                                  name="bursty_link"),
}

#: The spec forms :func:`get` parses besides the presets, with what each is.
FORMS = {
    "fixed:K": "a constant delay of K steps (K..K, mean K)",
    "uniform:LO:HI": "uniform over LO..HI (mean (LO + HI) / 2)",
    "pmf:P0,P1,...": "P(delay = k) = Pk",
    "iid:DELAY": "independent draws from DELAY's marginal (e.g. of a Markov channel)",
    "ms:DELAY@PERIOD": "a delay in milliseconds (ms:fixed:X, ms:uniform:LO:HI, ms:pmf:P0,P1,..., "
                       "ms:lognormal:SHIFT:MEDIAN:SIGMA:MAX) at PERIOD ms per agent step: "
                       "ceil(ms / PERIOD) steps",
    "markov:DELAY1/DELAY2@P11,P12/P21,P22": "a Markov channel: in link state i a packet's delay "
                                            "is drawn from DELAYi; the link moves to state j "
                                            "with probability Pij each step",
}


def names() -> list[str]:
    """Names :func:`get` accepts: the presets, then the forms (:data:`FORMS`)."""
    return sorted(PRESETS) + list(FORMS)


def get(name: str) -> DelayDistribution:
    """A named distribution: a preset, ``fixed:K``, ``uniform:LO:HI``,
    ``pmf:P0,P1,...`` (index = delay), ``iid:DELAY`` (independent draws from
    the marginal of ``DELAY``, e.g. of a Markov channel) or
    ``markov:DELAY1/DELAY2@P11,P12/P21,P22`` (:func:`markov`: a delay per link
    state, then the rows of the transition matrix)."""
    if not isinstance(name, str):
        raise TypeError(f"delay name must be a string, got {name!r}")
    key = name.strip().lower()
    if key in PRESETS:
        return PRESETS[key]()
    head, _, rest = key.partition(":")
    try:
        if head == "fixed" and rest:
            return fixed(int(rest))
        if head == "uniform" and rest:
            lo, hi = rest.split(":")
            return uniform(int(lo), int(hi))
        if head == "pmf" and rest:
            return _parse_pmf(rest)
        if head == "iid" and rest:
            return from_pmf(get(rest).pmf, name=key)
        if head == "markov" and rest:
            return _parse_markov(rest)
        if head == "ms" and rest:
            return _parse_milliseconds(rest)
    except ValueError as e:  # a ConfigError keeps its option placeholders for the caller
        kind = ConfigError if isinstance(e, ConfigError) else ValueError
        raise kind(f"bad delay spec {name!r}: {e.args[0] if e.args else e}") from e
    raise ValueError(f"unknown delay {name!r}; valid: {', '.join(names())}")


DelayLike = Union[None, str, DelayDistribution, Sequence[float], np.ndarray]


def resolve(delay: DelayLike) -> DelayDistribution:
    """Accepts ``None`` (no delay), a name, a distribution or a PMF vector."""
    if delay is None:
        return fixed(0)
    if isinstance(delay, DelayDistribution):
        return delay
    if isinstance(delay, str):
        return get(delay)
    return from_pmf(delay)
