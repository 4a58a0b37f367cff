"""Delay-corrected targets against plain numpy loops and a tabular fixed point."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dadac_jax.agent import targets
from tests.agent.reference import corrected_target, sampled_offset_targets

MODES = ("offset", "one")


# ----------------------------------------------------------------- references

def ref_weights(pmf, terminated, truncated, in_buffer):
    """docs/design.md section 4, one offset at a time."""
    n = len(pmf)
    valid = np.zeros(n, bool)
    for k in range(n):
        ok = True
        for j in range(k):  # no end at t..t+k-1
            if terminated[j] or truncated[j]:
                ok = False
        for j in range(k + 1):  # t..t+k written
            if not in_buffer[j]:
                ok = False
        valid[k] = ok
    total = sum(pmf[k] for k in range(n) if valid[k])
    if total <= 0:
        return np.zeros(n), False
    return np.array([pmf[k] / total if valid[k] else 0.0 for k in range(n)]), True


def ref_target(reward, next_value, terminated, weights, gamma, mode):
    out = 0.0
    for k in range(len(reward)):
        if weights[k] == 0:
            continue
        g = gamma ** max(k, 1) if mode == "offset" else gamma
        y = reward[k] + g * (1.0 - float(terminated[k])) * next_value[k]
        out += weights[k] * y
    return out


def all_flag_patterns(n):
    """Every (terminated, truncated, in_buffer) combination for a window of n;
    in_buffer as a written prefix (what a ring buffer produces) or with a hole."""
    bits = np.array(list(itertools.product([False, True], repeat=n)))
    buffers = [np.arange(n) < m for m in range(n + 1)] + [np.array([True] * (n - 1) + [False])[::-1]]
    rows = [(te, tr, ib) for te in bits for tr in bits for ib in buffers]
    te, tr, ib = (np.stack(x) for x in zip(*rows))
    return te, tr, ib


# ---------------------------------------------------------------------- tests

@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("pmf", [
    [0.1, 0.2, 0.3, 0.4],
    [0.0, 0.5, 0.0, 0.5],     # zeros inside the support (as after a convolution)
    [0.0, 0.0, 0.0, 1.0],     # fixed delay K
    [1.0, 0.0, 0.0, 0.0],     # one-hot at 0
])
def test_weights_and_targets_match_numpy_loops_on_every_flag_pattern(pmf, mode):
    pmf = np.asarray(pmf, np.float32)
    n = len(pmf)
    te, tr, ib = all_flag_patterns(n)
    rng = np.random.default_rng(0)
    reward = rng.normal(size=te.shape).astype(np.float32)
    value = (10 * rng.normal(size=te.shape)).astype(np.float32)
    gamma = 0.97

    w, valid = jax.jit(jax.vmap(
        lambda a, b, c: targets.offset_weights(pmf, a, b, in_buffer=c)))(te, tr, ib)
    y = jax.jit(jax.vmap(lambda r, v, t, ww: corrected_target(r, v, t, ww, gamma, mode)))(
        reward, value, te, w)
    w, valid, y = np.asarray(w), np.asarray(valid), np.asarray(y)
    assert np.all(np.isfinite(w)) and np.all(np.isfinite(y))
    for i in range(te.shape[0]):
        rw, rv = ref_weights(pmf, te[i], tr[i], ib[i])
        assert valid[i] == rv, (te[i], tr[i], ib[i])
        np.testing.assert_allclose(w[i], rw, rtol=1e-6, atol=1e-7)
        if rv:
            np.testing.assert_allclose(w[i].sum(), 1.0, rtol=1e-6)
            np.testing.assert_allclose(
                y[i], ref_target(reward[i], value[i], te[i], rw, gamma, mode), rtol=1e-5, atol=1e-4)
        else:
            assert np.all(w[i] == 0) and y[i] == 0


def test_without_in_buffer_means_all_written():
    te = jnp.array([False, True, False])
    tr = jnp.array([False, False, False])
    pmf = jnp.array([0.2, 0.3, 0.5])
    w1, v1 = targets.offset_weights(pmf, te, tr)
    w2, v2 = targets.offset_weights(pmf, te, tr, in_buffer=jnp.ones(3, bool))
    np.testing.assert_array_equal(w1, w2)
    np.testing.assert_allclose(w1, [0.4, 0.6, 0.0], rtol=1e-6)
    assert bool(v1) and bool(v2)


def test_no_valid_offset_gives_zero_weights_not_nan():
    pmf = jnp.array([0.0, 0.6, 0.4])  # p_0 = 0: an end at t leaves nothing
    w, valid = targets.offset_weights(pmf, jnp.array([True, False, False]), jnp.zeros(3, bool))
    assert not bool(valid)
    np.testing.assert_array_equal(w, np.zeros(3))
    w, valid = targets.offset_weights(pmf, jnp.zeros(3, bool), jnp.zeros(3, bool),
                                      in_buffer=jnp.array([True, False, False]))
    assert not bool(valid) and not np.any(np.isnan(w))


@pytest.mark.parametrize("mode", MODES)
def test_offset_discounts(mode):
    g = np.asarray(targets.offset_discounts(4, 0.9, mode))
    want = [0.9 ** max(k, 1) for k in range(5)] if mode == "offset" else [0.9] * 5
    np.testing.assert_allclose(g, want, rtol=1e-6)
    assert g[0] == np.float32(0.9) and g[1] == np.float32(0.9)  # exact, not exp(log)
    traced = jax.jit(lambda gm: targets.offset_discounts(4, gm, mode))(jnp.float32(0.9))
    np.testing.assert_array_equal(traced, g)


def test_bad_discount_mode_is_refused_by_name():
    with pytest.raises(ValueError, match="'two'"):
        targets.offset_discounts(3, 0.9, "two")
    with pytest.raises(ValueError, match="'gamma'"):
        targets.offset_targets(jnp.zeros(2), jnp.zeros(2), jnp.zeros(2, bool), 0.9,
                               discount_mode="gamma")


@pytest.mark.parametrize("mode", MODES)
def test_one_hot_at_zero_is_exactly_the_sac_target(mode):
    rng = np.random.default_rng(1)
    b, n = 64, 5
    reward = rng.normal(size=(b, n)).astype(np.float32)
    value = rng.normal(size=(b, n)).astype(np.float32)
    term = rng.random((b, n)) < 0.3
    trunc = rng.random((b, n)) < 0.3
    reward[:, 1:] = np.nan  # later offsets: anything, even NaN, must not leak
    value[:, 1:] = np.nan
    gamma = np.float32(0.99)
    pmf = jnp.array([1.0] + [0.0] * (n - 1))
    w, valid = jax.vmap(lambda a, c: targets.offset_weights(pmf, a, c))(term, trunc)
    y = jax.vmap(lambda r, v, t, ww: corrected_target(r, v, t, ww, gamma, mode))(
        reward, value, term, w)
    sac = reward[:, 0] + gamma * (1.0 - term[:, 0].astype(np.float32)) * value[:, 0]
    assert bool(jnp.all(valid))
    np.testing.assert_array_equal(np.asarray(y), sac.astype(np.float32))
    # Window of one (what sac/dsac sample) is the same thing.
    y1 = jax.vmap(lambda r, v, t: corrected_target(r, v, t, jnp.ones(1), gamma, mode))(
        reward[:, :1], value[:, :1], term[:, :1])
    np.testing.assert_array_equal(np.asarray(y1), sac.astype(np.float32))


def test_sampled_targets_use_clipped_noise():
    r = jnp.array([1.0, 2.0])
    z = sampled_offset_targets(r, jnp.array([3.0, 4.0]), jnp.array([2.0, 1.0]),
                               jnp.array([10.0, -0.5]), jnp.array([0.5, 0.25]),
                               jnp.array([False, False]), 0.9, "one")
    np.testing.assert_allclose(z, [1.0 + 0.9 * (3.0 + 2.0 * 3.0 - 0.5),
                                   2.0 + 0.9 * (4.0 - 0.5 - 0.25)], rtol=1e-6)


# ------------------------------------------------ tabular chain: fixed points

def _chain(seed, s=4):
    rng = np.random.default_rng(seed)
    p = rng.random((s, s)) + 0.1
    p /= p.sum(1, keepdims=True)
    return p, rng.normal(size=s)


def _iterate(operator, v0, iters=600):
    v = jnp.asarray(v0, jnp.float32)
    step = jax.jit(operator)
    for _ in range(iters):
        v = step(v)
    return np.asarray(v)


@pytest.mark.parametrize("mode", MODES)
def test_chain_fixed_point_matches_linear_solve(mode):
    """No episode ends: V = sum_k p_k (P^k R + g_k P^(k+1) V), solved exactly."""
    p_mat, r_vec = _chain(0)
    s = len(r_vec)
    pmf = np.array([0.2, 0.5, 0.3])
    kmax = len(pmf) - 1
    gamma = 0.9
    g = [gamma ** max(k, 1) if mode == "offset" else gamma for k in range(kmax + 1)]
    mp = np.linalg.matrix_power
    a = np.eye(s) - sum(pmf[k] * g[k] * mp(p_mat, k + 1) for k in range(kmax + 1))
    c = sum(pmf[k] * mp(p_mat, k) @ r_vec for k in range(kmax + 1))
    v_star = np.linalg.solve(a, c)

    # All state paths s_0 .. s_{K+1} from each start, with their probabilities.
    paths = np.array(list(itertools.product(range(s), repeat=kmax + 2)))  # [P, K+2]
    prob = np.prod(p_mat[paths[:, :-1], paths[:, 1:]], axis=1)
    rewards = jnp.asarray(r_vec[paths[:, :-1]], jnp.float32)  # r_{t+k} = R[s_{t+k}]
    start = paths[:, 0]
    no_end = jnp.zeros((len(paths), kmax + 1), bool)
    w, _ = jax.vmap(lambda t: targets.offset_weights(jnp.asarray(pmf, jnp.float32), t, t))(no_end)

    def operator(v):
        nv = v[paths[:, 1:]]  # V(next_obs_{t+k}) = V(s_{t+k+1})
        y = jax.vmap(lambda r, x, t, ww: corrected_target(r, x, t, ww, gamma, mode))(
            rewards, nv, no_end, w)
        return jax.ops.segment_sum(jnp.asarray(prob, jnp.float32) * y, start, num_segments=s)

    v = _iterate(operator, np.zeros(s))
    np.testing.assert_allclose(v, v_star, rtol=2e-4, atol=2e-4)


def _enumerate_episode_windows(p_mat, r_vec, q_term, u_trunc, n):
    """Every window of n transitions from each start state of a chain whose
    transitions terminate (prob q_term[s]) or hit a time limit (prob u_trunc);
    after an end the window holds NaN garbage (the next episode)."""
    out = []

    def rec(start, cur, prob, trans):
        if len(trans) == n or (trans and (trans[-1][2] or trans[-1][3])):
            out.append((start, prob, list(trans)))
            return
        if q_term[cur] > 0:
            rec(start, None, prob * q_term[cur], trans + [(r_vec[cur], -1, True, False)])
        for nxt in range(len(r_vec)):
            base = prob * (1 - q_term[cur]) * p_mat[cur, nxt]
            rec(start, nxt, base * (1 - u_trunc), trans + [(r_vec[cur], nxt, False, False)])
            rec(start, nxt, base * u_trunc, trans + [(r_vec[cur], nxt, False, True)])

    for s in range(len(r_vec)):
        rec(s, s, 1.0, [])
    return out


@pytest.mark.parametrize("mode", MODES)
def test_chain_with_episode_ends_fixed_point_matches_linear_solve(mode):
    """Terminations and time limits inside windows: the numpy reference builds
    the linear system V = c + M V with explicit loops over the windows."""
    p_mat, r_vec = _chain(3, s=3)
    s = len(r_vec)
    q_term = np.array([0.1, 0.3, 0.0])
    u_trunc = 0.15
    pmf = np.array([0.3, 0.3, 0.4])
    n = len(pmf)
    gamma = 0.9
    windows = _enumerate_episode_windows(p_mat, r_vec, q_term, u_trunc, n)

    m_mat, c_vec = np.zeros((s, s)), np.zeros(s)
    for start, prob, trans in windows:  # docs/design.md section 4, by hand
        length = len(trans)  # offsets 0..length-1 are valid
        total = sum(pmf[:length])
        for k, (r, nxt, term, _) in enumerate(trans):
            w = pmf[k] / total
            g = gamma ** max(k, 1) if mode == "offset" else gamma
            c_vec[start] += prob * w * r
            if not term:
                m_mat[start, nxt] += prob * w * g
    v_star = np.linalg.solve(np.eye(s) - m_mat, c_vec)

    rng = np.random.default_rng(0)
    num = len(windows)
    rew = np.full((num, n), np.nan, np.float32)
    nxt = np.zeros((num, n), np.int32)
    term = rng.random((num, n)) < 0.5  # garbage flags after the end
    trunc = rng.random((num, n)) < 0.5
    garbage = np.zeros((num, n), bool)
    starts, probs = np.zeros(num, np.int32), np.zeros(num, np.float32)
    for i, (start, prob, trans) in enumerate(windows):
        starts[i], probs[i] = start, prob
        garbage[i, len(trans):] = True
        for k, (r, nx, te, tr) in enumerate(trans):
            rew[i, k], nxt[i, k], term[i, k], trunc[i, k] = r, max(nx, 0), te, tr
    pmf32 = jnp.asarray(pmf, jnp.float32)
    w, valid = jax.vmap(lambda a, b: targets.offset_weights(pmf32, a, b))(term, trunc)
    assert bool(jnp.all(valid))

    def operator(v):
        nv = jnp.where(jnp.asarray(garbage), jnp.nan, v[nxt])  # NaN must not leak
        nv = jnp.where(jnp.asarray(term), jnp.nan, nv)  # nor a terminal next value
        y = jax.vmap(lambda r, x, t, ww: corrected_target(r, x, t, ww, gamma, mode))(
            rew, nv, term, w)
        return jax.ops.segment_sum(jnp.asarray(probs) * y, starts, num_segments=s)

    v = _iterate(operator, np.zeros(s))
    assert np.all(np.isfinite(v))
    np.testing.assert_allclose(v, v_star, rtol=2e-4, atol=2e-4)
