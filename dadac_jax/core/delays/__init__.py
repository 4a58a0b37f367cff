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

A :class:`MarkovDelay` is a channel whose delays are correlated in time: a
hidden link state follows a Markov chain (one step per agent step) and each
packet's delay is drawn from the PMF of the state the link is in when the
packet is sent (a Gilbert-Elliott channel with two states). Its ``pmf`` is
the stationary marginal, so everything that reads a delay's PMF (the value
correction, the ring sizes, ``convolve``) sees the marginal; the envs draw
from the chain. Presets: ``good_link``, ``congested_link``, ``bursty_link``.

``ms:DELAY@PERIOD`` is a delay given in milliseconds at ``PERIOD`` ms per
agent step (:mod:`dadac_jax.core.delays.milliseconds`). A
:class:`SensorGroup` puts a range of observation components behind a delay
of its own (:mod:`dadac_jax.core.delays.sensors`). The distributions
themselves are in :mod:`dadac_jax.core.delays.distributions`, their names
and spec strings in :mod:`dadac_jax.core.delays.specs`; this package
re-exports the public names.
"""

from __future__ import annotations

from .distributions import (MAX_DELAY, SUM_TOLERANCE, DelayDistribution, MarkovDelay, convolve,
                            fixed, from_pmf, uniform, with_loss)
from .milliseconds import from_milliseconds
from .sensors import SensorGroup, parse_sensor_group, sensor_groups
from .specs import FORMS, PRESETS, DelayLike, get, markov, names, resolve

__all__ = [
    "DelayDistribution",
    "MarkovDelay",
    "markov",
    "get",
    "resolve",
    "names",
    "fixed",
    "uniform",
    "from_pmf",
    "convolve",
    "from_milliseconds",
    "with_loss",
    "SensorGroup",
    "parse_sensor_group",
    "sensor_groups",
    "PRESETS",
    "FORMS",
    "MAX_DELAY",
    "SUM_TOLERANCE",
]
