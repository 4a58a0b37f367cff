"""Delays in milliseconds (``ms:DELAY@PERIOD``): the conversion to agent steps
against a plain-Python simulation of the timing (a packet sent at step t,
time t T, that takes x ms is first used at the first step whose time is at or
after its arrival), exact cases by hand, the config's control period, and
refusals naming the value."""

import math

import numpy as np
import pytest

from dadac_jax.core import delays
from dadac_jax.core.errors import ConfigError
from tests.support.runs import flags_config


def _first_step_at_or_after(sent_step: int, delay_ms: float, period_ms: float) -> int:
    """The timing itself, stepping the agent's clock (no ceil formula)."""
    arrival = sent_step * period_ms + delay_ms
    step = sent_step
    while step * period_ms < arrival - 1e-9:
        step += 1
    return step - sent_step


def _simulated(samples_ms, period_ms, k):
    d = [_first_step_at_or_after(3, x, period_ms) for x in samples_ms]
    return np.bincount(d, minlength=k + 1) / len(d)


@pytest.mark.parametrize("spec, samples", [
    ("ms:pmf:0.1,0,0.2,0.3,0,0.4@2", None),  # exact: every ms value with its probability
    ("ms:uniform:10:50@20", lambda rng, n: rng.uniform(10, 50, n)),
    ("ms:lognormal:10:40:0.5:100@20", None),  # about 5% above the timeout
])
def test_the_steps_are_the_first_agent_step_at_or_after_the_arrival(spec, samples):
    d = delays.get(spec)
    assert d.name == spec
    pmf = np.asarray(d.pmf, np.float64)
    if spec.startswith("ms:pmf"):
        probs = [0.1, 0, 0.2, 0.3, 0, 0.4]
        expect = np.zeros(len(pmf))
        for ms, p in enumerate(probs):
            expect[_first_step_at_or_after(0, ms, 2.0)] += p
        np.testing.assert_allclose(pmf, expect, atol=1e-6)
        return
    rng = np.random.default_rng(0)
    n = 100_000
    if samples is not None:
        x = samples(rng, n)
    else:  # X = 10 + LogNormal(ln 40, 0.5), kept where X <= 100 (the timeout)
        x = 10 + rng.lognormal(math.log(40), 0.5, 3 * n)
        x = x[x <= 100][:n]
    np.testing.assert_allclose(pmf, _simulated(x, 20.0, len(pmf) - 1), atol=0.006)


@pytest.mark.parametrize("spec, steps", [
    ("ms:fixed:0@20", 0), ("ms:fixed:20@20", 1), ("ms:fixed:21@20", 2), ("ms:fixed:133@20", 7),
    ("ms:uniform:40:40@20", 2),
])
def test_fixed_delays_convert_by_hand(spec, steps):
    d = delays.get(spec)
    assert d.is_deterministic and d.max_delay == steps


def test_the_config_gives_its_period_to_every_delay_in_milliseconds_and_saves_them_whole():
    c = flags_config("--env", "pendulum", "--obs-delay", "ms:uniform:10:50",
                     "--action-delay", "ms:fixed:30", "--control-period-ms", "20")
    assert (c.obs_delay, c.action_delay) == ("ms:uniform:10:50@20", "ms:fixed:30@20")
    np.testing.assert_allclose(c.delays.obs.pmf, [0, 0.25, 0.5, 0.25], atol=1e-6)
    assert c.delays.action.max_delay == 2 and c.to_dict()["control_period_ms"] == 20.0
    # a Markov state in milliseconds carries its own period
    m = delays.get("markov:fixed:1/ms:fixed:90@20@0.9,0.1/0.5,0.5")
    assert isinstance(m, delays.MarkovDelay) and m.max_delay == 5


@pytest.mark.parametrize("spec, says", [
    ("ms:fixed:133", "needs the control period: ms:fixed:133@PERIOD .* control_period_ms"),
    ("ms:fixed:133@0", "the control period must be a positive number of milliseconds, got 0.0"),
    ("ms:fixed:133@x", "the control period 'x' is not a number"),
    ("ms:fixed:-3@10", "a delay cannot be negative, got -3 ms"),
    ("ms:uniform:50:10@10", "needs 0 <= LO <= HI ms, got 50, 10"),
    ("ms:lognormal:10:40:0.5@20", "ms:lognormal:SHIFT:MEDIAN:SIGMA:MAX takes 4 number"),
    ("ms:lognormal:10:40:0:200@20", "SIGMA > 0"),
    ("ms:fixed:20000@1", "a delay of 20000 ms at 1 ms per step is 20000 agent steps, above the "
                         "largest supported delay"),
    ("ms:pmf:0.5,0.4@10", "must sum to 1, sums to 0.9"),
    ("ms:gauss:3@10", "unknown millisecond delay 'gauss'"),
])
def test_a_bad_delay_in_milliseconds_is_refused_naming_it(spec, says):
    with pytest.raises(ValueError, match=says):
        delays.get(spec)


def test_a_delay_whose_own_period_differs_from_the_runs_is_refused():
    with pytest.raises(ConfigError, match=r"obs_delay='ms:fixed:133@20' is given at 20 ms per "
                                          r"step, but control_period_ms=25.0 says another period"):
        flags_config("--env", "pendulum", "--delay", "ms:fixed:133@20",
                     "--control-period-ms", "25")
