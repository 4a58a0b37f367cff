"""Replay: time order, masks at the write head and the overwrite point, episodes."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dadac_jax.agent import targets
from dadac_jax.agent.replay import make_replay
from dadac_jax.core.types import Batch, Transition


def example(obs=2, act=1, extras=None):
    return Transition(obs=jnp.zeros((obs,)), action=jnp.zeros((act,)), reward=jnp.zeros(()),
                      next_obs=jnp.zeros((obs,)), terminated=jnp.zeros((), bool),
                      truncated=jnp.zeros((), bool), extras=extras or {})


def step_transitions(t, n_envs, done_every=None):
    """Env e at time t: obs = [t, e]; episodes end every done_every[e] steps."""
    e = jnp.arange(n_envs, dtype=jnp.float32)
    obs = jnp.stack([jnp.full((n_envs,), float(t)), e], axis=-1)
    if done_every is None:
        term = jnp.zeros((n_envs,), bool)
    else:
        term = (t + 1) % jnp.asarray(done_every) == 0
    trunc = jnp.zeros((n_envs,), bool) if done_every is None else ((t + 2) % 7 == 0) & ~term
    episode = jnp.zeros((n_envs,), jnp.int32)
    return Transition(obs=obs, action=jnp.full((n_envs, 1), float(t)),
                      reward=jnp.full((n_envs,), float(t)), next_obs=obs + jnp.array([1.0, 0.0]),
                      terminated=term, truncated=trunc, extras={"episode": episode})


def fill(replay, state, steps, n_envs, done_every=None):
    add = jax.jit(replay.add)
    ep = np.zeros(n_envs, np.int32)
    for t in range(steps):
        tr = step_transitions(t, n_envs, done_every)
        tr = tr._replace(extras={"episode": jnp.asarray(ep)})
        state = add(state, tr)
        ep = ep + np.asarray(tr.terminated | tr.truncated)
    return state


def test_init_shapes_and_dtypes():
    r = make_replay(10, 3, 4)
    s = r.init(example(extras={"true_obs": jnp.zeros((5,)), "k": jnp.zeros((), jnp.int32)}))
    assert s.data.obs.shape == (3, 10, 2) and s.data.obs.dtype == jnp.float32
    assert s.data.reward.shape == (3, 10) and s.data.terminated.dtype == jnp.bool_
    assert s.data.extras["true_obs"].shape == (3, 10, 5)
    assert s.data.extras["k"].dtype == jnp.int32
    assert s.pos.shape == (3,) and s.count.shape == (3,)
    # Nothing stored that the example does not have.
    assert set(make_replay(10, 3, 4).init(example()).data.extras) == set()


@pytest.mark.parametrize("steps", [2, 9, 23])  # partly filled, just wrapped, wrapped 3x
def test_windows_are_time_ordered_and_masked_at_head_and_overwrite_point(steps):
    cap, n_envs, window = 8, 3, 4
    r = make_replay(cap, n_envs, window)
    s = fill(r, r.init(example(extras={"episode": jnp.zeros((), jnp.int32)})), steps, n_envs)
    assert np.all(np.asarray(r.size(s)) == min(steps, cap))
    b = jax.jit(r.sample, static_argnums=2)(s, jax.random.key(0), 512)
    t = np.asarray(b.obs[..., 0])
    env = np.asarray(b.obs[..., 1])
    mask = np.asarray(b.mask)
    reward, action = np.asarray(b.reward), np.asarray(b.action)
    assert b.obs.shape == (512, window, 2) and mask.shape == (512, window)
    oldest = max(0, steps - cap)
    for i in range(512):
        assert mask[i, 0]  # offset 0 is always a stored transition
        start = t[i, 0]
        assert oldest <= start < steps
        for j in range(window):
            if mask[i, j]:
                assert t[i, j] == start + j  # consecutive, no jump over the overwrite point
                assert env[i, j] == env[i, 0]  # one env row per sample
                assert reward[i, j] == start + j and action[i, j, 0] == start + j
            else:
                assert start + j >= steps  # masked exactly past the newest transition
        assert mask[i].sum() == min(window, steps - start)
    # Every stored time is sampled as a start (uniform over stored data).
    assert set(np.unique(t[:, 0]).astype(int)) == set(range(oldest, steps))


def test_windows_never_cross_episode_ends_unmasked():
    cap, n_envs, window = 16, 4, 5
    r = make_replay(cap, n_envs, window)
    s = fill(r, r.init(example(extras={"episode": jnp.zeros((), jnp.int32)})), 40, n_envs,
             done_every=[3, 4, 5, 100])
    b = r.sample(s, jax.random.key(1), 1024)
    pmf = jnp.full((window,), 1.0 / window)
    w, valid = jax.vmap(lambda te, tr, m: targets.offset_weights(pmf, te, tr, in_buffer=m))(
        b.terminated, b.truncated, b.mask)
    w, ep, t = np.asarray(w), np.asarray(b.extras["episode"]), np.asarray(b.obs[..., 0])
    used = w > 0
    assert used.any(axis=1).all() and np.asarray(valid).all()
    assert not (used & ~np.asarray(b.mask)).any()
    for i in range(b.batch_size):
        for j in np.nonzero(used[i])[0]:
            assert ep[i, j] == ep[i, 0]  # the same episode as offset 0
            assert t[i, j] == t[i, 0] + j
    # Some windows do contain an episode end followed by the next episode (masked by w).
    assert ((ep != ep[:, :1]) & ~used).any()


def test_sampling_uses_only_the_rows_it_is_given():
    """What a shard_map shard sees: a slice of rows with the same layout."""
    r = make_replay(8, 6, 3)
    s = fill(r, r.init(example(extras={"episode": jnp.zeros((), jnp.int32)})), 11, 6)
    shard = jax.tree.map(lambda x: x[2:4], s)
    b = r.sample(shard, jax.random.key(0), 256)
    assert set(np.unique(np.asarray(b.obs[..., 1]))) == {2.0, 3.0}
    # add on a shard works on its own rows too
    shard = r.add(shard, jax.tree.map(lambda x: x[2:4], step_transitions(11, 6)))
    assert np.all(np.asarray(shard.count) == 12)


def test_empty_replay_is_fully_masked_and_jit_vmap_work():
    r = make_replay(5, 2, 3)
    s = r.init(example())
    b = r.sample(s, jax.random.key(0), 4)
    assert isinstance(b, Batch) and not np.asarray(b.mask).any()
    # vmapped over seeds
    states = jax.vmap(lambda _: r.init(example()))(jnp.arange(3))
    tr = jax.tree.map(lambda x: jnp.broadcast_to(x, (3,) + x.shape), step_transitions(0, 2))
    tr = tr._replace(extras={})
    states = jax.jit(jax.vmap(r.add))(states, tr)
    bs = jax.jit(jax.vmap(lambda st, k: r.sample(st, k, 4)))(states, jax.random.split(jax.random.key(0), 3))
    assert bs.obs.shape == (3, 4, 3, 2)
    assert np.asarray(bs.mask[:, :, 0]).all() and not np.asarray(bs.mask[:, :, 1:]).any()


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="capacity_per_env 3"):
        make_replay(3, 2, 4)
    with pytest.raises(ValueError, match="num_envs"):
        make_replay(8, 0, 4)
    r = make_replay(8, 2, 4)
    s = r.init(example())
    bad = step_transitions(0, 3)._replace(extras={})
    with pytest.raises(ValueError, match="shape"):
        r.add(s, bad)


def replay_nbytes(capacity_per_env, num_envs, ex):
    """Bytes of the state ``Replay.init`` builds (shapes only, nothing allocated)."""
    state = jax.eval_shape(make_replay(capacity_per_env, num_envs, 1).init, ex)
    return sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(state))


def test_stored_bytes_per_transition_humanoid():
    ex = example(obs=244, act=17)
    # obs + next_obs 2 x 244 x 4, action 17 x 4, reward 4, two bool flags; int32 pos, count
    assert replay_nbytes(10, 1, ex) == 10 * (2 * 244 * 4 + 17 * 4 + 4 + 2) + 8 == 10 * 2026 + 8
    assert replay_nbytes(1_000_000, 1, ex) < 2.1e9  # about 1.9 GiB: fits 24 GiB with room to train
    with_true = example(obs=244, act=17, extras={"true_obs": jnp.zeros((244,))})
    assert replay_nbytes(10, 1, with_true) == 10 * (2026 + 976) + 8
