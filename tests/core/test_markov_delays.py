"""dadac_jax.core.delays: Markov channels (a hidden link state chooses each
packet's delay PMF): the stationary marginal against a plain-Python power
iteration, the spec string and its round trips, the presets, refusals."""

import jax
import numpy as np
import pytest

from dadac_jax.core import delays


def _power_stationary(p, steps=5000):
    """pi by iterating pi <- pi P from the uniform distribution (plain Python)."""
    s = len(p)
    pi = [1.0 / s] * s
    for _ in range(steps):
        pi = [sum(pi[i] * p[i][j] for i in range(s)) for j in range(s)]
    return pi


@pytest.mark.parametrize("states, p", [
    (["fixed:1", "uniform:3:6"], [[0.9, 0.1], [0.4, 0.6]]),
    (["gamma", [0.0, 0.0, 0.5, 0.5], "fixed:0"], [[0.5, 0.3, 0.2], [0.1, 0.8, 0.1], [0.0, 0.5, 0.5]]),
    (["uniform:2:4"], [[1.0]]),
])
def test_the_marginal_is_the_stationary_mix_of_the_state_pmfs(states, p):
    m = delays.markov(states, p)
    pi = _power_stationary(p)
    np.testing.assert_allclose(m.stationary, pi, atol=1e-6)
    parts = [np.asarray(delays.resolve(s).pmf, np.float64) for s in states]
    k = max(len(x) for x in parts)
    expect = sum(w * np.pad(x, (0, k - len(x))) for w, x in zip(pi, parts))
    expect = expect[: np.nonzero(expect > 0)[0][-1] + 1]
    np.testing.assert_allclose(m.pmf, expect, atol=1e-6)
    assert m.max_delay == len(expect) - 1 and m.states == len(states)
    np.testing.assert_allclose(m.pmfs.sum(axis=1), 1.0, atol=1e-6)
    # the marginal serves as any delay's PMF: the total delay convolves it
    total = delays.convolve(m, delays.fixed(2))
    np.testing.assert_allclose(total.pmf[2:], m.pmf, atol=1e-6)


def test_the_spec_names_the_channel_and_parses_back_to_it():
    m = delays.markov(["fixed:1", [0.0, 0.0, 0.25, 0.75]], [[0.9, 0.1], [0.5, 0.5]])
    assert m.name == "markov:fixed:1/pmf:0,0,0.25,0.75@0.9,0.1/0.5,0.5"
    again = delays.get(m.name)
    assert isinstance(again, delays.MarkovDelay) and again == m and again.name == m.name
    assert delays.DelayDistribution.from_dict(m.to_dict()) == m
    # a Markov channel is not its marginal, which iid: gives
    iid = delays.get("iid:" + m.name)
    assert type(iid) is delays.DelayDistribution and iid != m and m != iid
    np.testing.assert_array_equal(iid.pmf, m.pmf)
    other = delays.markov(["fixed:1", [0.0, 0.0, 0.25, 0.75]], [[0.8, 0.2], [0.5, 0.5]])
    assert other != m
    # a pytree whose leaves are the three arrays (jit takes it as an argument)
    leaves = jax.tree.leaves(m)
    assert [np.shape(x) for x in leaves] == [(4,), (2, 4), (2, 2)]
    assert jax.jit(lambda d: d.mean)(m) == pytest.approx(float(m.mean))


@pytest.mark.parametrize("name, stationary, mean", [
    ("good_link", [0.9375, 0.0625], 1.65625),
    ("congested_link", [0.5, 0.5], 4.25),
    ("bursty_link", [5 / 6, 1 / 6], 2.0),
])
def test_the_link_presets(name, stationary, mean):
    m = delays.get(name)
    assert isinstance(m, delays.MarkovDelay) and m.name == name
    np.testing.assert_allclose(m.stationary, stationary, atol=1e-6)
    assert float(m.mean) == pytest.approx(mean, abs=1e-5)
    assert name in delays.names()


@pytest.mark.parametrize("spec, says", [
    ("markov:fixed:1/fixed:2@0.9,0.2/0.5,0.5", "not stochastic: row 0 sums to 1.1"),
    ("markov:fixed:1/fixed:2@0.9,-0.1/0.5,0.5", "negative or non-finite entry"),
    ("markov:fixed:1/fixed:2@1,0/0,1", "more than one stationary distribution"),
    ("markov:fixed:1@0.5,0.5/0.5,0.5", "must be 1 x 1"),
    ("markov:fixed:1/fixed:2@0.5,0.5/1", "rows of different lengths"),
    ("markov:fixed:1/pmf:0.5,0.6@0.5,0.5/0.5,0.5", "pmf:0.5,0.6.*sums to 1.1"),
    ("markov:fixed:1/gama@0.5,0.5/0.5,0.5", "unknown delay 'gama'"),
    ("markov:fixed:1/fixed:2@0.5,x/0.5,0.5", "rows of numbers"),
    ("markov:fixed:1/fixed:2", "markov:STATE1/STATE2@P11,P12/P21,P22"),
    ("pmf:0.5,0.4", "must sum to 1, sums to 0.9"),
    ("iid:nope", "unknown delay 'nope'"),
])
def test_a_bad_channel_is_refused_naming_the_value(spec, says):
    with pytest.raises(ValueError, match=says.replace("(", r"\(").replace(")", r"\)")):
        delays.get(spec)


def test_a_markov_state_cannot_itself_be_markov():
    with pytest.raises(ValueError, match="link state 1 .* is itself a Markov channel"):
        delays.markov(["fixed:1", "bursty_link"], [[0.5, 0.5], [0.5, 0.5]])
