"""Delay distributions: probability mass functions over whole agent steps.

A :class:`DelayDistribution` holds a PMF ``p`` with ``p[k] = P(delay = k)``
for ``k = 0..K`` (index = delay in agent steps, 0 = no delay). ``K`` (the
``max_delay``) is the largest delay with non-zero probability, so it fixes the
shape of every ring buffer and target window built from the distribution.

The value is a pytree whose only leaf is ``pmf``: it can be passed into
``jax.jit`` (the shape, hence ``max_delay``, is static) or closed over as a
constant. Constructors validate on the host and refuse a PMF that is empty,
non-finite, negative or does not sum to 1, naming the offending value.

Presets are the tables of the DADAC paper's reference implementation
(``gamma``, ``double_gaussian``, ``uniform``), see docs/design.md section 2.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "DelayDistribution",
    "get",
    "resolve",
    "names",
    "fixed",
    "uniform",
    "from_pmf",
    "convolve",
    "PRESETS",
    "MAX_DELAY",
]

#: The largest delay, in agent steps, a distribution may reach (the total
#: delay too). The delay queues hold ``max_delay + 1`` packets per env and the
#: corrected targets evaluate every offset up to it, so memory and compute grow
#: with it; a larger value is refused before anything is allocated.
MAX_DELAY = 1000

#: Tolerance on ``sum(pmf) == 1``. The paper's tables are given to 5 digits.
SUM_TOLERANCE = 1e-3

# Probabilities for delay 1, 2, ... (delay 0 has probability 0 in all three).
_GAMMA = (0.40438, 0.29753, 0.16418, 0.08053, 0.03703, 0.01635)
_DOUBLE_GAUSSIAN = (
    0.03982, 0.12356, 0.15381, 0.13144, 0.10588,
    0.13168, 0.15682, 0.11015, 0.04098, 0.00586,
)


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
        return from_pmf(d["pmf"], name=d.get("name", "custom"))

    def __repr__(self) -> str:
        return (f"DelayDistribution(name={self.name!r}, max_delay={self.max_delay}, "
                f"mean={float(self.mean):.3f})")

    def __eq__(self, other) -> bool:
        if not isinstance(other, DelayDistribution):
            return NotImplemented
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


def _with_zero(tail: Sequence[float]) -> np.ndarray:
    return np.concatenate([[0.0], np.asarray(tail, np.float64)])


#: The paper's named distributions (index = delay).
PRESETS = {
    "gamma": lambda: from_pmf(_with_zero(_GAMMA), name="gamma"),
    "double_gaussian": lambda: from_pmf(_with_zero(_DOUBLE_GAUSSIAN), name="double_gaussian"),
    "uniform": lambda: from_pmf(_with_zero(np.full(9, 1.0 / 9.0)), name="uniform"),
    "none": lambda: fixed(0),
}


def names() -> list[str]:
    """Names :func:`get` accepts (plus the forms ``fixed:K`` and ``uniform:LO:HI``)."""
    return sorted(PRESETS) + ["fixed:K", "uniform:LO:HI"]


def get(name: str) -> DelayDistribution:
    """A named distribution: a preset, ``fixed:K`` or ``uniform:LO:HI``."""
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
    except ValueError as e:
        raise ValueError(f"bad delay spec {name!r}: {e}") from e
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
