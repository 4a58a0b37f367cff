"""Delays given in milliseconds, converted to agent steps by the control period.

The agent acts every ``T`` ms (the control period). A packet sent at step
``t`` (time ``t T``) that takes ``x`` ms reaches the other side at ``t T + x``
and is first used at the first step at or after that time, step
``t + ceil(x / T)``; a packet that takes 0 ms is used in the step it is sent.
So a delay of ``X`` ms is ``d = ceil(X / T)`` steps, and

    P(d = 0) = P(X = 0),    P(d = k) = P((k - 1) T < X <= k T)  for k >= 1,

which is exact for each form below (no sampling):

* ``fixed:X``: always ``X`` ms;
* ``uniform:LO:HI``: uniform on the interval [LO, HI] ms;
* ``pmf:P0,P1,...``: ``P(X = i ms) = Pi``;
* ``lognormal:SHIFT:MEDIAN:SIGMA:MAX``: a shifted log-normal,
  ``X = SHIFT + exp(N(ln MEDIAN, SIGMA^2))``, conditioned on ``X <= MAX`` ms
  (the network's timeout: a longer packet counts as never sent).
"""

from __future__ import annotations

import math

import numpy as np

from .distributions import MAX_DELAY, DelayDistribution, from_pmf

__all__ = ["FORMS", "from_milliseconds"]

#: The delay forms in milliseconds, with their parameters.
FORMS = ("fixed:X", "uniform:LO:HI", "pmf:P0,P1,...", "lognormal:SHIFT:MEDIAN:SIGMA:MAX")


def _steps(x_ms: float, period_ms: float) -> int:
    """``ceil(x / T)``, a whole ratio counted as itself (float rounding aside)."""
    return max(0, math.ceil(x_ms / period_ms - 1e-9))


_PARAMS = {"fixed": "fixed:X", "uniform": "uniform:LO:HI",
           "lognormal": "lognormal:SHIFT:MEDIAN:SIGMA:MAX"}


def _numbers(kind: str, text: str, count: int) -> list[float]:
    try:
        values = [float(v) for v in text.split(":")]
    except ValueError:
        values = []
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise ValueError(f"ms:{kind}:{text}: ms:{_PARAMS[kind]} takes {count} number(s), in "
                         "milliseconds")
    return values


def _check_reach(spec: str, max_ms: float, period_ms: float) -> int:
    k = _steps(max_ms, period_ms)
    if k > MAX_DELAY:
        raise ValueError(f"{spec}: a delay of {max_ms:g} ms at {period_ms:g} ms per step is {k} "
                         f"agent steps, above the largest supported delay (MAX_DELAY = "
                         f"{MAX_DELAY} steps)")
    return k


def _interval_pmf(cdf, max_ms: float, period_ms: float, k: int) -> np.ndarray:
    """``P(d = j) = cdf(min(j T, max)) - cdf((j - 1) T)`` for ``j = 1..k``."""
    edges = [min(j * period_ms, max_ms) for j in range(k + 1)]
    p = np.array([0.0] + [cdf(edges[j]) - cdf(edges[j - 1]) for j in range(1, k + 1)])
    return np.clip(p, 0.0, None)


def from_milliseconds(dist: str, period_ms: float) -> DelayDistribution:
    """The delay, in agent steps of ``period_ms`` ms, of the millisecond
    delay ``dist`` (one of :data:`FORMS`); named ``ms:DIST@PERIOD``. A
    ValueError names a bad form, parameter or period, and a delay that
    reaches past ``MAX_DELAY`` steps once converted."""
    if not (isinstance(period_ms, (int, float)) and math.isfinite(period_ms) and period_ms > 0):
        raise ValueError(f"the control period must be a positive number of milliseconds, got "
                         f"{period_ms!r}")
    spec = f"ms:{dist}@{period_ms:g}"
    kind, _, args = dist.partition(":")
    if kind == "fixed":
        (x,) = _numbers(kind, args, 1)
        if x < 0:
            raise ValueError(f"{spec}: a delay cannot be negative, got {x:g} ms")
        k = _check_reach(spec, x, period_ms)
        p = np.zeros(k + 1)
        p[k] = 1.0
    elif kind == "uniform":
        lo, hi = _numbers(kind, args, 2)
        if not 0 <= lo <= hi:
            raise ValueError(f"{spec}: uniform:LO:HI needs 0 <= LO <= HI ms, got {lo:g}, {hi:g}")
        k = _check_reach(spec, hi, period_ms)
        if hi == lo:
            p = np.zeros(k + 1)
            p[k] = 1.0
        else:
            p = _interval_pmf(lambda x: min(max((x - lo) / (hi - lo), 0.0), 1.0), hi, period_ms, k)
            p[0] = 0.0
    elif kind == "pmf":
        try:
            probs = from_pmf([float(v) for v in args.split(",")], name="ms").pmf
        except ValueError as e:
            raise ValueError(f"{spec}: {e}") from None
        k = _check_reach(spec, len(probs) - 1, period_ms)
        p = np.zeros(k + 1)
        for ms, q in enumerate(np.asarray(probs, np.float64)):
            p[_steps(ms, period_ms)] += q
    elif kind == "lognormal":
        shift, median, sigma, max_ms = _numbers(kind, args, 4)
        if not (shift >= 0 and median > 0 and sigma > 0 and max_ms > shift):
            raise ValueError(f"{spec}: lognormal:SHIFT:MEDIAN:SIGMA:MAX needs SHIFT >= 0, "
                             f"MEDIAN > 0, SIGMA > 0 and MAX > SHIFT ms")
        k = _check_reach(spec, max_ms, period_ms)

        def cdf(x):  # P(X <= x), X = SHIFT + LogNormal(ln MEDIAN, SIGMA)
            if x <= shift:
                return 0.0
            return 0.5 * (1.0 + math.erf((math.log(x - shift) - math.log(median))
                                         / (sigma * math.sqrt(2.0))))

        p = _interval_pmf(cdf, max_ms, period_ms, k)
        if p.sum() <= 0:
            raise ValueError(f"{spec}: no mass below MAX = {max_ms:g} ms")
        p = p / p.sum()  # conditioned on X <= MAX
    else:
        raise ValueError(f"{spec}: unknown millisecond delay {kind!r}; valid: "
                         + ", ".join(f"ms:{f}@PERIOD" for f in FORMS))
    return from_pmf(p, name=spec)
