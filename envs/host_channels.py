"""One delayed stream of the host wrapper (:mod:`dadac_envs.gymnasium_delay`),
in numpy: its delay PMF, a Markov channel's link state, packet loss.

The draws are those of the JAX transform (:mod:`dadac_envs.delay_queues`): an
inverse CDF from one uniform per packet, a Markov channel's delay from the
PMF of its link state and the link's move from one more uniform, a loss from
one more. Only numpy is imported here: the host wrapper works without JAX.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

__all__ = ["as_pmf", "MarkovChannel", "Stream", "check_loss", "LOST", "SUM_TOLERANCE"]

#: Tolerance on ``sum(pmf) == 1`` (the same as :mod:`dadac_jax.core.delays`).
SUM_TOLERANCE = 1e-3


def as_pmf(delay: Any) -> np.ndarray:
    """A validated float64 PMF (index = delay), trailing zeros trimmed, sum 1.

    Accepts ``None`` (no delay), an int ``k >= 0`` (fixed delay), a 1-D
    vector of probabilities, or an object with a ``.pmf`` attribute.
    """
    if delay is None:
        return np.ones(1)
    if isinstance(delay, (bool, np.bool_)):
        raise ValueError(f"delay must be None, an int, a PMF or have .pmf, got {delay!r}")
    if isinstance(delay, (int, np.integer)):
        if delay < 0:
            raise ValueError(f"a fixed delay must be >= 0, got {delay}")
        p = np.zeros(int(delay) + 1)
        p[-1] = 1.0
        return p
    if isinstance(delay, str):
        raise ValueError(f"delay names need dadac_jax.core.delays: pass delays.get({delay!r}).pmf")
    probs = getattr(delay, "pmf", delay)
    try:
        p = np.asarray(probs, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"delay PMF must be a vector of numbers, got {probs!r}") from e
    if p.ndim != 1 or p.size == 0:
        raise ValueError(f"delay PMF must be a non-empty 1-D vector (index = delay), got {probs!r}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"delay PMF has a non-finite entry: {p.tolist()}")
    if np.any(p < 0):
        raise ValueError(f"delay PMF has a negative entry: {p.tolist()}")
    total = float(p.sum())
    if abs(total - 1.0) > SUM_TOLERANCE:
        raise ValueError(f"delay PMF sums to {total}, not 1: {p.tolist()}")
    nz = np.nonzero(p > 0)[0]
    return p[: nz[-1] + 1] / total


class MarkovChannel(NamedTuple):
    """A Markov channel in numpy (:class:`dadac_jax.core.delays.MarkovDelay`
    has the same attributes and is taken as it is): ``pmf`` the stationary
    marginal ``[K + 1]``, ``pmfs`` each link state's delay PMF ``[S, K + 1]``,
    ``transition`` the link state's row-stochastic ``[S, S]`` matrix,
    ``stationary`` its stationary distribution ``[S]``."""

    pmf: np.ndarray
    pmfs: np.ndarray
    transition: np.ndarray
    stationary: np.ndarray


def _inverse_cdf(p: np.ndarray) -> np.ndarray:
    """Per row of ``p``, the cumulative sums an inverse-CDF draw compares a
    uniform with (2, never reached, where no mass is left above the index),
    as :func:`dadac_envs.delay_queues.inverse_cdf_table`."""
    cdf = np.cumsum(p, axis=-1)[..., :-1]
    rest = np.cumsum(p[..., ::-1], axis=-1)[..., ::-1][..., 1:]
    return np.where(rest > 0, cdf, 2.0)


def _rows(what: str, rows, width: int) -> np.ndarray:
    """``rows`` as ``[n, width]`` probability rows, each validated by :func:`as_pmf`."""
    p = np.asarray(rows, np.float64)
    if p.ndim != 2 or p.shape[1] != width:
        raise ValueError(f"a Markov channel's {what} must be a matrix with {width} columns, got "
                         f"shape {p.shape}")
    out = np.zeros_like(p)
    for i, row in enumerate(p):
        try:
            q = as_pmf(row)
        except ValueError as e:
            raise ValueError(f"a Markov channel's {what}, row {i}: {e}") from None
        out[i, : q.size] = q
    return out


def check_loss(name: str, p) -> float:
    """A packet-loss probability in [0, 1) (as ``dadac_jax.core.validation.check_loss``)."""
    if isinstance(p, (bool, np.bool_)) or not isinstance(p, (int, float, np.integer, np.floating)) \
            or not 0.0 <= float(p) < 1.0:
        raise ValueError(f"{name} must be in [0, 1), got {p!r}")
    return float(p)


#: The arrival step of a lost packet: never reached (as ``dadac_envs.delay_queues.LOST``).
LOST = 2**31 - 1


class Stream:
    """One delayed stream: a PMF, its inverse-CDF table and its max delay;
    for a Markov channel also its link state, which runs on across episodes."""

    __slots__ = ("pmf", "max_delay", "size", "cdf", "fixed", "link_cdf", "transition_cdf",
                 "stationary_cdf", "link")

    def __init__(self, delay):
        self.pmf = as_pmf(delay)
        self.max_delay = self.pmf.shape[0] - 1
        self.size = self.max_delay + 1
        self.fixed = int(np.count_nonzero(self.pmf > 0)) == 1
        self.cdf = np.cumsum(self.pmf)[:-1]
        self.link = None
        self.link_cdf = None
        if getattr(delay, "transition", None) is not None:  # a Markov channel
            pmfs = _rows("pmfs", delay.pmfs, self.size)
            self.link_cdf = _inverse_cdf(pmfs)
            self.transition_cdf = _inverse_cdf(_rows("transition", delay.transition, len(pmfs)))
            self.stationary_cdf = _inverse_cdf(as_pmf(delay.stationary))

    @property
    def markov(self) -> bool:
        return self.link_cdf is not None

    def start(self, rng: np.random.Generator) -> None:
        """A Markov channel's link state drawn from its stationary distribution."""
        if self.markov:
            self.link = int(np.sum(rng.random() >= self.stationary_cdf))

    def draw(self, rng: np.random.Generator) -> int:
        if self.fixed:
            return self.max_delay
        if self.markov:  # from the PMF of the link state the packet is sent in
            return int(np.sum(rng.random() >= self.link_cdf[self.link]))
        # P(sum(u >= cdf) = k) = pmf[k], as in envs.delay_queues.draw_delay.
        return int(np.searchsorted(self.cdf, rng.random(), side="right"))

    def move(self, rng: np.random.Generator) -> None:
        """A Markov channel's link state takes its step."""
        if self.markov:
            self.link = int(np.sum(rng.random() >= self.transition_cdf[self.link]))
