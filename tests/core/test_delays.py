"""dadac_jax.core.delays: the paper's presets, fixed/uniform/convolve, sampling, validation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dadac_jax.core import delays

# docs/design.md section 2, probabilities for delay 1, 2, ... (delay 0 has mass 0).
GAMMA = [.40438, .29753, .16418, .08053, .03703, .01635]
DOUBLE_GAUSSIAN = [.03982, .12356, .15381, .13144, .10588, .13168, .15682, .11015, .04098, .00586]


@pytest.mark.parametrize("name, tail, support, mean", [
    ("gamma", GAMMA, (1, 6), 2.10),
    ("double_gaussian", DOUBLE_GAUSSIAN, (1, 10), 5.00),
    ("uniform", [1 / 9] * 9, (1, 9), 5.00),
])
def test_presets_match_design_tables(name, tail, support, mean):
    d = delays.get(name)
    pmf = np.asarray(d.pmf)
    assert pmf.dtype == np.float32
    assert d.max_delay == support[1] == len(tail)
    assert pmf[0] == 0.0
    # The tables sum to 1 within rounding; the stored pmf is renormalised.
    np.testing.assert_allclose(pmf[1:], np.asarray(tail) / np.sum(tail), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(pmf[1:], tail, atol=1e-5)
    assert list(d.support) == list(range(support[0], support[1] + 1))
    assert abs(float(d.mean) - mean) < 0.01
    assert abs(float(pmf.sum()) - 1.0) < 1e-6
    assert not d.is_deterministic


def test_names_and_none():
    for n in ("gamma", "double_gaussian", "uniform", "none"):
        assert n in delays.names()
    assert delays.get("none") == delays.fixed(0)
    assert delays.resolve(None) == delays.fixed(0)
    assert delays.get(" Gamma ") == delays.get("gamma")


@pytest.mark.parametrize("k", [0, 1, 3, 7])
def test_fixed(k):
    d = delays.fixed(k)
    expected = np.zeros(k + 1, np.float32)
    expected[k] = 1
    np.testing.assert_array_equal(np.asarray(d.pmf), expected)
    assert d.max_delay == k and d.is_deterministic and float(d.mean) == k
    assert delays.get(f"fixed:{k}") == d
    s = d.sample(jax.random.PRNGKey(k), (50,))
    assert s.dtype == jnp.int32 and s.shape == (50,)
    np.testing.assert_array_equal(np.asarray(s), k)


@pytest.mark.parametrize("lo, hi", [(0, 0), (1, 4), (2, 9)])
def test_uniform(lo, hi):
    d = delays.uniform(lo, hi)
    p = np.asarray(d.pmf)
    assert d.max_delay == hi
    np.testing.assert_allclose(p[lo:], 1.0 / (hi - lo + 1), rtol=1e-6)
    np.testing.assert_array_equal(p[:lo], 0.0)
    np.testing.assert_allclose(float(d.mean), (lo + hi) / 2, rtol=1e-6)
    assert delays.get(f"uniform:{lo}:{hi}") == d
    assert delays.uniform(1, 9) == delays.get("uniform")


def test_convolve_maths():
    a = delays.from_pmf([0.5, 0.5])          # 0 or 1
    b = delays.from_pmf([0.0, 0.25, 0.75])   # 1 or 2
    c = delays.convolve(a, b)
    np.testing.assert_allclose(np.asarray(c.pmf), [0.0, 0.125, 0.5, 0.375], atol=1e-7)
    assert c.max_delay == a.max_delay + b.max_delay
    np.testing.assert_allclose(float(c.mean), float(a.mean) + float(b.mean), rtol=1e-6)
    # fixed(0) is the identity, fixed(k) a shift.
    g = delays.get("gamma")
    assert delays.convolve(g, delays.fixed(0)) == g
    shifted = np.asarray(delays.convolve(g, delays.fixed(2)).pmf)
    np.testing.assert_allclose(shifted[2:], np.asarray(g.pmf), atol=1e-7)
    np.testing.assert_array_equal(shifted[:2], 0.0)
    gd = delays.convolve(g, delays.get("double_gaussian"))
    assert gd.max_delay == 16
    np.testing.assert_allclose(float(gd.mean), float(g.mean) + 5.0, atol=0.01)
    np.testing.assert_allclose(np.asarray(gd.pmf),
                               np.convolve(np.asarray(g.pmf, np.float64),
                                           np.asarray(delays.get("double_gaussian").pmf, np.float64)),
                               atol=1e-6)


@pytest.mark.parametrize("name", ["gamma", "double_gaussian", "uniform"])
def test_sample_frequencies(name):
    d = delays.get(name)
    n = 200_000
    s = np.asarray(d.sample(jax.random.PRNGKey(1), (n,)))
    assert s.dtype == np.int32 and s.min() >= 0 and s.max() <= d.max_delay
    freq = np.bincount(s, minlength=d.max_delay + 1) / n
    p = np.asarray(d.pmf, np.float64)
    # 5 standard errors per bin; zero-probability delays never drawn.
    tol = 5 * np.sqrt(p * (1 - p) / n) + 1e-9
    assert np.all(np.abs(freq - p) <= tol), (freq, p)
    assert np.all(freq[p == 0] == 0)


def test_sample_deterministic_per_key_and_shape():
    d = delays.get("gamma")
    k = jax.random.PRNGKey(3)
    np.testing.assert_array_equal(np.asarray(d.sample(k, (7, 3))), np.asarray(d.sample(k, (7, 3))))
    assert d.sample(k).shape == ()
    # Works under jit with the distribution as an argument (pmf is the leaf).
    out = jax.jit(lambda dist, key: dist.sample(key, (4,)))(d, k)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(d.sample(k, (4,))))


def test_from_pmf_trims_and_renormalises():
    d = delays.from_pmf([0.2, 0.8, 0.0, 0.0])
    assert d.max_delay == 1
    d2 = delays.from_pmf([0.5, 0.5004])
    assert abs(float(np.sum(np.asarray(d2.pmf))) - 1.0) < 1e-6
    assert delays.resolve([0.0, 1.0]) == delays.fixed(1)
    assert delays.resolve(np.array([0.0, 0.0, 1.0])) == delays.fixed(2)
    assert delays.resolve(delays.get("gamma")) is not None


def test_roundtrip_dict():
    g = delays.get("double_gaussian")
    assert delays.DelayDistribution.from_dict(g.to_dict()) == g


@pytest.mark.parametrize("bad, needle", [
    ([], "empty"),
    ([0.5, -0.1, 0.6], "-0.1"),
    ([0.5, float("nan"), 0.5], "nan"),
    ([0.5, float("inf")], "inf"),
    ([0.3, 0.3], "0.6"),
    ([0.7, 0.7], "1.4"),
    ([[0.5, 0.5]], "1-D"),
    (["a", "b"], "'a'"),
])
def test_invalid_pmf_raises_naming_value(bad, needle):
    with pytest.raises(ValueError) as e:
        delays.from_pmf(bad)
    assert needle in str(e.value)
    with pytest.raises(ValueError):
        delays.resolve(bad)


def test_unknown_name_lists_valid_ones():
    with pytest.raises(ValueError) as e:
        delays.get("gauss")
    msg = str(e.value)
    assert "'gauss'" in msg
    for n in ("gamma", "double_gaussian", "uniform", "fixed:K"):
        assert n in msg


@pytest.mark.parametrize("spec", ["fixed:-1", "fixed:x", "uniform:5:2", "uniform:1", "fixed:1.5"])
def test_bad_specs(spec):
    with pytest.raises(ValueError) as e:
        delays.get(spec)
    assert spec in str(e.value)


@pytest.mark.parametrize("k", [-1, 1.5, True, math.nan, "3"])
def test_bad_fixed(k):
    with pytest.raises(ValueError) as e:
        delays.fixed(k)
    assert repr(k) in str(e.value)


def test_bad_uniform():
    with pytest.raises(ValueError, match="lo=4, hi=2"):
        delays.uniform(4, 2)
    with pytest.raises(ValueError, match="-1"):
        delays.uniform(-1, 2)


def test_convolve_type_error():
    with pytest.raises(TypeError):
        delays.convolve(delays.fixed(1), [1.0])
