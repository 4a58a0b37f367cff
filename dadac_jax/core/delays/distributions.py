"""Delay distributions: the PMF pytree, its constructors, and a Markov
channel's (:mod:`dadac_jax.core.delays` documents them and parses their names)."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

#: The largest delay, in agent steps, a distribution may reach (the total
#: delay too). The delay queues hold ``max_delay + 1`` packets per env and the
#: corrected targets evaluate every offset up to it, so memory and compute grow
#: with it; a larger value is refused before anything is allocated.
MAX_DELAY = 1000

#: Tolerance on ``sum(pmf) == 1``. The paper's tables are given to 5 digits.
SUM_TOLERANCE = 1e-3

@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True, eq=False)
class DelayDistribution:
    """A distribution over integer delays ``0..max_delay`` (agent steps).

    Attributes:
      pmf: float32 array ``[max_delay + 1]``; ``pmf[k] = P(delay = k)``.
      name: a label for logs and configs (``"gamma"``, ``"fixed:3"``, ...).
    """

    pmf: jax.Array
    name: str = "custom"

    # -- pytree protocol: ``pmf`` is the leaf, ``name`` is static metadata.
    def tree_flatten(self):
        return (self.pmf,), (self.name,)

    @classmethod
    def tree_unflatten(cls, aux, children):
        obj = object.__new__(cls)
        object.__setattr__(obj, "pmf", children[0])
        object.__setattr__(obj, "name", aux[0])
        return obj

    @property
    def max_delay(self) -> int:
        """K, the largest delay with non-zero probability (static)."""
        return int(np.shape(self.pmf)[0]) - 1

    @property
    def support(self) -> np.ndarray:
        """The delays with non-zero probability (host-side)."""
        return np.nonzero(np.asarray(self.pmf) > 0)[0]

    @property
    def mean(self) -> jax.Array:
        """E[delay] = sum_k k p_k."""
        pmf = jnp.asarray(self.pmf)
        return jnp.sum(jnp.arange(pmf.shape[0], dtype=pmf.dtype) * pmf)

    @property
    def is_deterministic(self) -> bool:
        """True when one delay has all the mass (host-side)."""
        return int(np.count_nonzero(np.asarray(self.pmf) > 0)) == 1

    def sample(self, key: jax.Array, shape: Sequence[int] = ()) -> jax.Array:
        """Draws int32 delays of the given shape: ``P(d = k) = pmf[k]``."""
        pmf = jnp.asarray(self.pmf)
        if pmf.shape[0] == 1:  # fixed(0): no randomness to draw
            return jnp.zeros(tuple(shape), jnp.int32)
        logits = jnp.where(pmf > 0, jnp.log(jnp.where(pmf > 0, pmf, 1.0)), -jnp.inf)
        return jax.random.categorical(key, logits, shape=tuple(shape)).astype(jnp.int32)

    def to_dict(self) -> dict:
        """A JSON-serialisable description (``from_dict`` inverts it)."""
        return {"name": self.name, "pmf": [float(x) for x in np.asarray(self.pmf)]}

    @staticmethod
    def from_dict(d: dict) -> "DelayDistribution":
        if "transition" in d:  # a Markov channel
            return markov_of([from_pmf(row) for row in d["pmfs"]], d["transition"], d["name"])
        return from_pmf(d["pmf"], name=d.get("name", "custom"))

    def __repr__(self) -> str:
        return (f"DelayDistribution(name={self.name!r}, max_delay={self.max_delay}, "
                f"mean={float(self.mean):.3f})")

    def __eq__(self, other) -> bool:
        if not isinstance(other, DelayDistribution):
            return NotImplemented
        if type(self) is not type(other):  # a Markov channel is not its marginal
            return False
        a, b = np.asarray(self.pmf), np.asarray(other.pmf)
        return a.shape == b.shape and bool(np.allclose(a, b, atol=1e-7))

    def __hash__(self) -> int:
        return hash(tuple(np.round(np.asarray(self.pmf, np.float64), 7)))


def from_pmf(probs, name: str = "custom") -> DelayDistribution:
    """Validates ``probs`` (index = delay) and returns the distribution.

    Refused, with the offending value in the message: an empty or non-1-D
    vector, a NaN or infinite entry, a negative entry, or a sum further than
    ``SUM_TOLERANCE`` from 1. The PMF is renormalised to sum to exactly 1
    (within float32) and trailing zeros are trimmed, so ``max_delay`` is the
    largest delay with non-zero probability.
    """
    if isinstance(probs, jax.core.Tracer):
        raise TypeError("from_pmf validates on the host: pass a concrete array, not a traced one")
    try:
        p = np.asarray(probs, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"delay PMF must be a vector of numbers, got {probs!r}") from e
    if p.ndim != 1:
        raise ValueError(f"delay PMF must be 1-D (index = delay), got shape {p.shape}: {probs!r}")
    if p.size == 0:
        raise ValueError("delay PMF is empty: give at least one probability (index = delay)")
    bad = np.nonzero(~np.isfinite(p))[0]
    if bad.size:
        raise ValueError(f"delay PMF has a non-finite entry {p[bad[0]]} at delay {bad[0]}: {p.tolist()}")
    neg = np.nonzero(p < 0)[0]
    if neg.size:
        raise ValueError(f"delay PMF has a negative entry {p[neg[0]]} at delay {neg[0]}: {p.tolist()}")
    total = float(p.sum())
    if abs(total - 1.0) > SUM_TOLERANCE:
        raise ValueError(f"delay PMF must sum to 1, sums to {total:.6g}: {p.tolist()}")
    last = int(np.nonzero(p > 0)[0][-1])
    if last > MAX_DELAY:
        raise ValueError(f"delay PMF {name!r} reaches a delay of {last} agent steps, above the "
                         f"largest supported delay (MAX_DELAY = {MAX_DELAY})")
    p = p[: last + 1] / total
    return DelayDistribution(pmf=np.asarray(p, dtype=np.float32), name=name)


def _whole(v) -> bool:
    """True for a non-negative whole number (int, or a float like 3.0)."""
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        return False
    return bool(np.isfinite(v)) and float(v).is_integer() and v >= 0


def _check_bound(what: str, k: int) -> None:
    if k > MAX_DELAY:
        raise ValueError(f"{what} {k} is above the largest supported delay "
                         f"(MAX_DELAY = {MAX_DELAY} agent steps)")


def fixed(k: int) -> DelayDistribution:
    """A constant delay of ``k`` agent steps; ``fixed(0)`` is the undelayed MDP."""
    if not _whole(k):
        raise ValueError(f"fixed delay must be a non-negative integer, got {k!r}")
    k = int(k)
    _check_bound("fixed delay", k)
    p = np.zeros(k + 1)
    p[k] = 1.0
    return from_pmf(p, name=f"fixed:{k}")


def uniform(lo: int, hi: int) -> DelayDistribution:
    """Uniform over the integer delays ``lo..hi`` inclusive."""
    for v in (lo, hi):
        if not _whole(v):
            raise ValueError(f"uniform delay bounds must be non-negative integers, got {v!r}")
    lo, hi = int(lo), int(hi)
    _check_bound("uniform delay bound hi", hi)
    if hi < lo:
        raise ValueError(f"uniform delay needs lo <= hi, got lo={lo}, hi={hi}")
    p = np.zeros(hi + 1)
    p[lo:] = 1.0 / (hi - lo + 1)
    return from_pmf(p, name=f"uniform:{lo}:{hi}")


def convolve(a: DelayDistribution, b: DelayDistribution) -> DelayDistribution:
    """Distribution of the sum of independent delays ``a + b`` (e.g. obs + action).

    ``P(a + b = k) = sum_j P(a = j) P(b = k - j)``.
    """
    for v in (a, b):
        if not isinstance(v, DelayDistribution):
            raise TypeError(f"convolve takes two DelayDistribution values, got {v!r}")
    p = np.convolve(np.asarray(a.pmf, np.float64), np.asarray(b.pmf, np.float64))
    return from_pmf(p, name=f"{a.name}+{b.name}")


def with_loss(dist: DelayDistribution, loss: float) -> DelayDistribution:
    """The total delay a learner is told when a packet of the pair is lost
    with probability ``loss`` (``1 - (1 - obs_loss)(1 - action_loss)``): a
    loss counts as a delay of ``K`` or later (``K = dist.max_delay``, the
    window's last offset, where the value correction and the estimator put
    every delay past it), so ``p'(k) = (1 - loss) p(k) + loss [k = K]``.
    ``loss = 0`` returns ``dist``."""
    if not loss:
        return dist
    p = (1.0 - float(loss)) * np.asarray(dist.pmf, np.float64)
    p[-1] += float(loss)
    return from_pmf(p, name=f"{dist.name}+loss:{float(loss):g}")


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True, eq=False)
class MarkovDelay(DelayDistribution):
    """A delay channel driven by a hidden link state (a Markov chain).

    The link is in state ``s_t`` (one of ``S``) when the packet of agent step
    ``t`` is sent; the packet's delay is drawn from ``pmfs[s_t]``, then the
    link moves: ``P(s_{t+1} = j | s_t = i) = transition[i, j]``. The chain
    has one stationary distribution ``pi`` (``pi transition = pi``), the
    link starts in a state drawn from it, and ``pmf = pi @ pmfs`` is the
    channel's marginal delay PMF. :meth:`sample` draws from the marginal
    (independent draws); the envs draw from the chain.

    Attributes:
      pmf: float32 ``[K + 1]``, the stationary marginal.
      pmfs: float32 ``[S, K + 1]``, the delay PMF of each link state.
      transition: float32 ``[S, S]``, row-stochastic.
      name: the spec :func:`get` parses back to this channel.
    """

    pmfs: jax.Array = None
    transition: jax.Array = None

    def tree_flatten(self):
        return (self.pmf, self.pmfs, self.transition), (self.name,)

    @classmethod
    def tree_unflatten(cls, aux, children):
        obj = object.__new__(cls)
        for field, value in zip(("pmf", "pmfs", "transition"), children):
            object.__setattr__(obj, field, value)
        object.__setattr__(obj, "name", aux[0])
        return obj

    @property
    def states(self) -> int:
        """S, the number of link states (static)."""
        return int(np.shape(self.transition)[0])

    @property
    def stationary(self) -> np.ndarray:
        """pi, the stationary distribution of the link state (host-side)."""
        p = np.asarray(self.transition, np.float64)
        return _stationary(p / p.sum(axis=1, keepdims=True))

    def to_dict(self) -> dict:
        return {**super().to_dict(),
                "pmfs": [[float(x) for x in row] for row in np.asarray(self.pmfs)],
                "transition": [[float(x) for x in row] for row in np.asarray(self.transition)]}

    def __repr__(self) -> str:
        return (f"MarkovDelay(name={self.name!r}, states={self.states}, "
                f"max_delay={self.max_delay}, mean={float(self.mean):.3f})")

    def __eq__(self, other) -> bool:
        if not DelayDistribution.__eq__(self, other):
            return False
        return all(np.shape(a) == np.shape(b) and bool(np.allclose(a, b, atol=1e-7))
                   for a, b in ((self.pmfs, other.pmfs), (self.transition, other.transition)))

    def __hash__(self) -> int:
        return hash((DelayDistribution.__hash__(self),
                     tuple(np.round(np.asarray(self.transition, np.float64), 7).ravel())))


def _stationary(p: np.ndarray) -> np.ndarray:
    """The stationary distribution of the stochastic matrix ``p`` (solves
    ``pi p = pi, sum pi = 1``); a ValueError when it is not unique."""
    s = p.shape[0]
    a = np.vstack([p.T - np.eye(s), np.ones((1, s))])
    if np.linalg.matrix_rank(p.T - np.eye(s), tol=1e-6) != s - 1:
        raise ValueError(f"the link-state chain {p.tolist()} has more than one stationary "
                         "distribution: its states fall into separate closed classes, and the "
                         "link would stay in whichever it starts in")
    pi = np.linalg.lstsq(a, np.concatenate([np.zeros(s), [1.0]]), rcond=None)[0]
    pi = np.clip(pi, 0.0, None)
    return pi / pi.sum()


def stochastic_matrix(transition, states: int) -> np.ndarray:
    """``transition`` as a validated ``[states, states]`` row-stochastic matrix."""
    try:
        p = np.asarray(transition, np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"link transition matrix must be numbers, got {transition!r}") from e
    if p.shape != (states, states):
        raise ValueError(f"link transition matrix must be {states} x {states} (one row and "
                         f"column per link state), got shape {p.shape}: {transition!r}")
    if not np.all(np.isfinite(p)) or np.any(p < 0):
        raise ValueError(f"link transition matrix has a negative or non-finite entry: {p.tolist()}")
    sums = p.sum(axis=1)
    bad = np.nonzero(np.abs(sums - 1.0) > SUM_TOLERANCE)[0]
    if bad.size:
        raise ValueError(f"link transition matrix is not stochastic: row {bad[0]} sums to "
                         f"{sums[bad[0]]:.6g}, not 1: {p.tolist()}")
    return p / sums[:, None]


def markov_of(dists: Sequence[DelayDistribution], transition, name: str) -> MarkovDelay:
    """The :class:`MarkovDelay` of link-state delays ``dists`` (none of them
    Markov) and ``transition``, named ``name``: the matrix is validated
    (:func:`markov` in :mod:`dadac_jax.core.delays` says what is refused)."""
    p = stochastic_matrix(transition, len(dists))
    pi = _stationary(p)
    k = max(d.max_delay for d in dists)
    pmfs = np.zeros((len(dists), k + 1))
    for i, d in enumerate(dists):
        pmfs[i, : d.max_delay + 1] = np.asarray(d.pmf, np.float64)
    marginal = from_pmf(pi @ pmfs, name=name)
    return MarkovDelay(pmf=marginal.pmf, name=name, pmfs=np.asarray(pmfs, np.float32),
                       transition=np.asarray(p, np.float32))
