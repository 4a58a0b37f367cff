"""The two cheaper estimators of the value-corrected target: sampled offsets
(``LearnerConfig.offset_samples``) and shared segments (``segment_length``).

* the draws follow the offset weights (episode cut included) and weigh
  ``sum(w) / M`` each;
* the sampled critic gradient, averaged over keys, is the exact gradient
  (distributional and expected-value critics; the targets deterministic, so
  the exact gradient is one number);
* the segment path's targets equal a window-by-window numpy computation
  from the same per-position network outputs, with segments that cross an
  episode end and reach the newest data; ``replay.sample_segments`` returns
  consecutive transitions of one row, masked past the newest;
* the estimators' settings are refused where they cannot apply, by name.

(Each estimator learning the delayed test task: ``test_learning.py``.)
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dadac_jax.agent import algorithms, estimators as E, learner as L, updates as U
from dadac_jax.agent.learner_config import LearnerConfig
from dadac_jax.agent.replay import make_replay, segment_windows
from dadac_jax.core.types import Batch, Transition
from tests.agent.test_learner_by_hand import (ACT, B, GAMMA, KEY, OBS, PMF, compiled, f64, initial_state,
                                  make_batch, random_windows, ref_discounts, ref_offset_weights)
from tests.support.runs import cli_refusal


def view_of(batch):
    return L.critic_view(algorithms.get("dadac"), batch, 0, L.default_policy_input)


# ------------------------------------------------------------------ the draws

def test_draws_follow_the_offset_weights():
    """40,000 draws per window: frequencies within 0.012 of the weights
    (6 standard errors at most), never an offset of weight 0, each draw
    weighted sum(w) / M. A sampler drawing from the PMF before the episode
    cut, uniformly over the support or one offset off misses by > 0.1."""
    batch = make_batch()
    flags = [np.asarray(x) for x in (batch.terminated, batch.truncated, batch.mask)]
    w, valid = ref_offset_weights(np.array(PMF), *flags)
    m, keys = 4, jax.random.split(jax.random.key(0), 10_000)
    draw = jax.jit(jax.vmap(jax.vmap(lambda k, wi: E.draw_offsets(k, wi, m), (None, 0)),
                            (0, None)))
    offsets, weights = draw(keys, jnp.asarray(w, jnp.float32))  # [keys, B, M]
    offsets, weights = np.asarray(offsets), np.asarray(weights)
    assert offsets.shape == (10_000, B, m) and offsets.dtype == np.int32
    for i in range(B):
        if not valid[i]:  # no weight: offset 0, weight 0, left out of the loss
            assert (offsets[:, i] == 0).all() and (weights[:, i] == 0).all()
            continue
        freq = np.bincount(offsets[:, i].ravel(), minlength=len(PMF)) / offsets[:, i].size
        np.testing.assert_allclose(freq, w[i], atol=0.012)
        assert not np.isin(offsets[:, i], np.nonzero(w[i] == 0)[0]).any()
        np.testing.assert_allclose(weights[:, i], w[i].sum() / m, rtol=1e-6)


def test_draws_are_a_function_of_the_key():
    w = jnp.asarray([0.1, 0.2, 0.3, 0.4])
    a = E.draw_offsets(jax.random.key(1), w, 8)[0]
    np.testing.assert_array_equal(a, E.draw_offsets(jax.random.key(1), w, 8)[0])
    assert not np.array_equal(a, E.draw_offsets(jax.random.key(2), w, 8)[0])


def test_prepared_draws_gather_their_offsets():
    """prepare with draws: every entry is its offset's reward, end flag,
    next observation; weight-0 entries (samples without weight) zeroed."""
    batch = make_batch()
    sampled = E.sampled_offsets(E.make_target_offsets(PMF, "offset"), 3)
    prep = jax.jit(lambda b, k: sampled.prepare(view_of(b), k, ACT))(batch, KEY)
    off = np.asarray(prep.offsets)
    assert off.shape == (B, 3) and prep.noise.shape == (B, 3, ACT)
    rows = np.arange(B)[:, None]
    used = np.asarray(prep.weights) > 0
    for field, got in (("reward", prep.reward), ("terminated", prep.terminated),
                       ("next_obs", prep.next_obs)):
        x = np.asarray(getattr(batch, field))[rows, off]
        keep = used if x.ndim == 2 else used[..., None]
        np.testing.assert_array_equal(got, np.where(keep, x, np.zeros((), x.dtype)))
    assert np.isfinite(np.asarray(prep.next_obs)).all()


# ------------------------------------------------- unbiased critic gradient

def _per_offset_values(seed=3):
    """Target-network outputs per window offset ``[B, W, ...]``, zero std: the
    targets are then a deterministic function of the offset."""
    rng = np.random.default_rng(seed)
    mean = rng.normal(size=(B, len(PMF), 2)).astype(np.float32)
    ent = rng.normal(size=(B, len(PMF))).astype(np.float32)
    return mean, np.zeros_like(mean), ent


def _loss_grad(c, state, distributional, estimator, prep, values, batch):
    tgt = U.critic_targets(estimator, prep, batch.terminated, values, jnp.float32(GAMMA),
                           jax.random.key(5), distributional)
    obs0 = jnp.where(prep.valid[:, None], batch.obs[:, 0], 0.0)
    act0 = jnp.where(prep.valid[:, None], batch.action[:, 0], 0.0)
    loss = lambda p: U.critic_loss(  # noqa: E731
        c.learner.critic, p, obs0, act0, tgt, prep.weights, prep.valid, state.b, state.omega,
        state.step == 0, state.hparams.tau_b, distributional, 0.1, 3.0)[0]
    return jax.grad(loss)(state.target_critic)  # any parameters of the critic's shape


@pytest.mark.parametrize("algo", ["dadac", "sac_vc"])
def test_sampled_gradient_is_unbiased(algo):
    """The mean over 4,000 keys of the M = 2 critic gradient is the exact
    gradient: within 3% (relative L2), where one key's gradient is more than
    5% off. Drawing uniformly over the valid offsets, or discounting every
    draw as offset 0, fails it."""
    c = compiled(algo, "offset")  # offset discounts: a draw must use its own offset's
    distributional = algo == "dadac"
    state = initial_state(c, "fresh")
    batch = make_batch()
    mean, std, ent = _per_offset_values()
    std_or_none = (lambda x: jnp.asarray(x)) if distributional else (lambda x: None)

    offsets = E.make_target_offsets(PMF, "offset")
    exact_estimator = E.exact(offsets)
    prep = exact_estimator.prepare(view_of(batch), KEY, ACT)
    sup = offsets.support
    exact_values = U.TargetValues(jnp.asarray(mean[:, sup]), std_or_none(std[:, sup]),
                                  jnp.asarray(ent[:, sup]))
    exact = _loss_grad(c, state, distributional, exact_estimator, prep, exact_values, batch)

    estimator = E.sampled_offsets(offsets, 2)

    def sampled(key):
        p = estimator.prepare(view_of(batch), key, ACT)
        rows = jnp.arange(B)[:, None]
        values = U.TargetValues(jnp.asarray(mean)[rows, p.offsets],
                                std_or_none(jnp.asarray(std)[rows, p.offsets]),
                                jnp.asarray(ent)[rows, p.offsets])
        return _loss_grad(c, state, distributional, estimator, p, values, batch)

    grads = jax.jit(jax.vmap(sampled))(jax.random.split(jax.random.key(9), 4000))
    flat = lambda g: np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)])  # noqa: E731
    mean_grad, exact_flat = flat(jax.tree.map(lambda x: jnp.mean(x, 0), grads)), flat(exact)
    err = np.linalg.norm(mean_grad - exact_flat) / np.linalg.norm(exact_flat)
    one = flat(jax.tree.map(lambda x: x[0], grads))
    assert np.linalg.norm(one - exact_flat) / np.linalg.norm(exact_flat) > 0.05  # draws matter
    assert err < 0.03, err


# --------------------------------------------------------------- segments

LENGTH = 4  # windows per segment
SEGMENTS = 3


def make_segments() -> Batch:
    """Three segments of 4 windows of W = 4 (7 positions each): segment 0 has
    no end, segment 1 terminates at position 2 and is truncated at 4,
    segment 2 reaches the newest data at position 3 (NaN from there on)."""
    obs, action, reward, next_obs, terminated, truncated, mask = random_windows(
        np.random.default_rng(7), SEGMENTS, LENGTH + len(PMF) - 1)
    terminated[1, 2] = True
    truncated[1, 4] = True
    mask[2, 3:] = False
    for x in (obs, action, reward, next_obs):
        x[2, 3:] = np.nan
    return Batch(*(jnp.asarray(x) for x in (obs, action, reward, next_obs, terminated,
                                            truncated, mask)))


def test_segment_windows_are_consecutive_positions():
    seg = make_segments()
    win = segment_windows(seg, len(PMF))
    assert win.reward.shape == (SEGMENTS * LENGTH, len(PMF))
    for n in range(SEGMENTS):
        for i in range(LENGTH):
            for field in Batch._fields[:-1]:
                np.testing.assert_array_equal(getattr(win, field)[n * LENGTH + i],
                                              getattr(seg, field)[n, i:i + len(PMF)])


@pytest.mark.parametrize("mode", ["one", "offset"])
@pytest.mark.parametrize("distributional", [True, False])
def test_segment_targets_against_numpy(mode, distributional):
    seg = make_segments()
    estimator = E.segments(E.make_target_offsets(PMF, mode), LENGTH)
    prep = estimator.prepare(view_of(seg), KEY, ACT)
    p = LENGTH + len(PMF) - 1
    assert prep.next_obs.shape == (SEGMENTS, p, OBS)  # once per position, not per window
    assert np.isfinite(np.asarray(prep.next_obs)).all()  # unwritten positions zeroed
    rng = np.random.default_rng(3)
    mean = rng.normal(size=(SEGMENTS, p, 2)).astype(np.float32)
    std = np.abs(rng.normal(size=(SEGMENTS, p, 2))).astype(np.float32) + 0.1
    ent = rng.normal(size=(SEGMENTS, p)).astype(np.float32)
    values = U.TargetValues(jnp.asarray(mean), jnp.asarray(std) if distributional else None,
                            jnp.asarray(ent))
    k_z = jax.random.key(11)
    windows = segment_windows(seg, len(PMF))
    tgt = U.critic_targets(estimator, prep, windows.terminated, values, jnp.float32(GAMMA), k_z,
                           distributional)

    xi = np.clip(f64(jax.random.normal(k_z, (SEGMENTS * LENGTH, len(PMF)))), -3, 3)
    g = ref_discounts(GAMMA, len(PMF), mode)
    te, tr, r, m = (np.asarray(x) for x in (seg.terminated, seg.truncated, seg.reward, seg.mask))
    checked = 0
    for n in range(SEGMENTS):
        for i in range(LENGTH):
            b, pos = n * LENGTH + i, slice(i, i + len(PMF))
            w, ok = ref_offset_weights(np.array(PMF), te[None, n, pos], tr[None, n, pos],
                                       m[None, n, pos])
            np.testing.assert_allclose(prep.weights[b], w[0], rtol=1e-6, atol=1e-7)
            assert bool(prep.valid[b]) == bool(ok[0])
            y_bar = 0.0
            for k in range(len(PMF)):
                if w[0, k] == 0:
                    continue
                t = i + k
                boot = g[k] * (1.0 - te[n, t])
                y = r[n, t] + boot * (f64(mean[n, t]).min() - ent[n, t])
                np.testing.assert_allclose(tgt.y[b, k], y, rtol=1e-5, atol=1e-5)
                y_bar += w[0, k] * y
                if distributional:
                    h = 0 if mean[n, t, 0] <= mean[n, t, 1] else 1
                    z = r[n, t] + boot * (mean[n, t, h] + std[n, t, h] * xi[b, k] - ent[n, t])
                    np.testing.assert_allclose(tgt.z[b, k], z, rtol=1e-5, atol=1e-5)
                checked += 1
            np.testing.assert_allclose(tgt.y_bar[b], y_bar, rtol=1e-5, atol=1e-5)
    # segment 2: its windows 2 and 3 hold no weighted offset before the newest data
    np.testing.assert_array_equal(prep.valid[2 * LENGTH:], [True, True, False, False])
    assert checked >= 19  # offsets checked, of 3 x 4 windows


def test_sample_segments_reads_consecutive_transitions_of_one_row():
    """Segments of a ring that has wrapped: positions are consecutive logical
    times of one row, masked from the newest transition on."""
    cap, rows, window, length = 16, 3, 4, 5
    replay = make_replay(cap, rows, window)
    example = Transition(jnp.zeros((1,)), jnp.zeros((1,)), jnp.zeros(()), jnp.zeros((1,)),
                         jnp.zeros((), bool), jnp.zeros((), bool))
    state = replay.init(example)
    add = jax.jit(replay.add)
    for t in range(21):  # row r holds time t as obs = 100 r + t
        obs = (100.0 * jnp.arange(rows) + t)[:, None]
        state = add(state, Transition(obs, obs, obs[:, 0], obs, jnp.zeros(rows, bool),
                                      jnp.zeros(rows, bool)))
    seg = jax.jit(lambda s, k: replay.sample_segments(s, k, 256, length))(state, jax.random.key(0))
    assert seg.obs.shape == (256, length + window - 1, 1)
    obs, mask = np.asarray(seg.obs[..., 0]), np.asarray(seg.mask)
    row, t0 = obs[:, 0] // 100, obs[:, 0] % 100
    assert ((t0 >= 21 - cap) & (t0 < 21)).all()  # starts over the stored times
    span = np.arange(length + window - 1)
    np.testing.assert_array_equal(mask, (t0[:, None] + span) < 21)
    np.testing.assert_array_equal(np.where(mask, obs, 0.0),
                                  np.where(mask, 100 * row[:, None] + t0[:, None] + span, 0.0))
    assert len(np.unique(t0)) > 10 and len(np.unique(row)) == rows
    with pytest.raises(ValueError, match="span 17 transitions, more than the 16 slots"):
        replay.sample_segments(state, jax.random.key(0), 4, 14)


@pytest.mark.parametrize("kw", [dict(offset_samples=2), dict(segment_length=4)])
def test_update_cycle_equals_sequential_updates_with_an_estimator(kw):
    cfg = LearnerConfig(algo="dadac", hidden_sizes=(16, 16), batch_size=8, **kw)
    learner = L.make_learner(cfg, OBS, ACT, PMF)
    length = cfg.segment_length
    seg = make_segments() if length > 1 else make_batch()
    n = seg.reward.shape[0]
    if length > 1:
        seg = jax.tree.map(lambda x: x[:2], seg)  # 2 segments x 4 windows = the batch of 8
    batches = jax.tree.map(lambda x: jnp.stack([x, x[::-1]]), seg)
    state = learner.init(jax.random.key(0))
    key = jax.random.key(4)
    cs, cm = jax.jit(learner.update_cycle)(state, batches, key)
    s = state
    for i, k in enumerate(jax.random.split(key, 2)):
        s, m = jax.jit(learner.update)(s, jax.tree.map(lambda x: x[i], batches), k)
        np.testing.assert_allclose(cm["critic_loss"][i], m["critic_loss"], rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree.leaves(cs), jax.tree.leaves(s)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert n >= 2


# ------------------------------------------------------------- refusals

def test_make_estimator_chooses_one():
    offsets = E.make_target_offsets(PMF, "one")
    assert E.make_estimator(offsets).name == "exact"
    assert E.make_estimator(offsets, offset_samples=2).name == "sampled_offsets"
    segments = E.make_estimator(offsets, segment_length=LENGTH)
    assert segments.name == "segments" and segments.segment_length == LENGTH



@pytest.mark.parametrize("kw, message", [
    (dict(algo="sac", offset_samples=1), "offset_samples=1 applies to the value-corrected "
     "target only .*sac has a one-step target"),
    (dict(algo="state_aug_mlp", segment_length=2), "segment_length=2 .*state_aug_mlp"),
    (dict(algo="bpql", offset_samples=1), "bpql has a one-step target"),
    (dict(offset_samples=0), "offset_samples must be a positive integer"),
    (dict(segment_length=0), "segment_length must be a positive integer"),
    (dict(batch_size=256, segment_length=3), "batch_size 256 is not a multiple of segment_length 3"),
    (dict(offset_samples=1, segment_length=2), "two estimators of the same target: choose one"),
])
def test_estimator_settings_are_refused_by_name(kw, message):
    with pytest.raises(ValueError, match=message):
        LearnerConfig(**kw)


def test_learner_refuses_a_segment_batch_too_short():
    cfg = LearnerConfig(algo="dadac", hidden_sizes=(8,), batch_size=8, segment_length=4)
    learner = L.make_learner(cfg, OBS, ACT, PMF)
    with pytest.raises(ValueError, match="shorter than the 7 transitions of a segment of 4 "
                                         "windows of 4"):
        learner.update(learner.init(jax.random.key(0)), make_batch(), jax.random.key(1))


FAST = ["--env", "pendulum", "--delay", "gamma", "--preset", "fast", "--steps", "2000"]


@pytest.mark.parametrize("module, argv, message", [
    ("run", ["--algo", "sac", "--offset-samples", "1"],
     "--offset-samples 1 applies to the value-corrected target only (dadac, sac_vc); sac has "
     "a one-step target"),
    ("run", ["--algo", "state_aug_mlp", "--segment-length", "4"], "state_aug_mlp has a one-step"),
    ("run", ["--offset-samples", "0"], "offset_samples must be a positive integer"),
    ("run", ["--segment-length", "3"], "--batch-size 64 is not a multiple of --segment-length 3"),
    ("run", ["--offset-samples", "1", "--segment-length", "2"], "choose one"),
    ("compare", ["--algos", "dadac,sac", "--offset-samples", "2"],
     "sac: --offset-samples 2 applies to the value-corrected target only"),
])
def test_cli_refuses_estimator_flags_with_exit_2(module, argv, message, tmp_path, capsys):
    import importlib
    main = importlib.import_module(f"experiments.{module}").main
    assert message in cli_refusal(main, FAST + argv + ["--out", str(tmp_path / "run")], capsys)
    assert not (tmp_path / "run").exists()


def test_cli_refuses_segments_longer_than_the_replay(tmp_path, capsys):
    """L + W - 1 transitions must fit a replay row: refused before compiling."""
    from experiments import run
    code = run.main(FAST + ["--segment-length", "64", "--replay-size", "60",
                            "--out", str(tmp_path / "run")])
    assert code == 2
    err = capsys.readouterr().err
    assert ("fewer than the 70 consecutive transitions of one segment of 64 dadac windows of 7"
            in err and "--segment-length" in err), err
