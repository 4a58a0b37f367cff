"""Per-environment, time-ordered ring-buffer replay (pure, jittable).

Each environment row keeps its own transitions in time order in a ring of
``capacity_per_env`` slots, so a training sample can be a *window* of
``window`` consecutive transitions ``t .. t+window-1`` of one environment,
as the delay-corrected targets need (docs/design.md section 4).

Layout: every leaf of :class:`ReplayState` has the env row as its leading
axis (data ``[N, C, ...]``, pointers ``[N]``), so the state can be split
across devices along rows (``shard_map``) or regrouped by reshaping, and
:func:`Replay.sample <make_replay>` draws only from the rows it is given.

Logical time ``t`` of a row (its ``t``-th written transition) lives in slot
``t % C``; with ``n`` written, times ``max(0, n - C) .. n - 1`` are present.
A window starts uniformly at one of those times, so every stored transition
is equally likely to be offset 0; positions at logical time ``>= n`` (past
the newest transition, which in the ring is where the oldest data is about to
be overwritten) are masked out: ``mask`` is False there and that data must
not be used. Episode boundaries are not masked here; the flags are in the
window and :func:`dadac_jax.agent.targets.offset_weights` cuts at them.

Stored dtypes: floating leaves as float32, bools as bool, integers as int32.
Only the fields of the example transition are stored (extras only when a
learner asks for them).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dadac_jax.core.types import Batch, Transition
from dadac_jax.core.validation import check_int

__all__ = [
    "ReplayState",
    "Replay",
    "make_replay",
    "segment_windows",
    "windows_of_positions",
    "stored_dtype",
]


class ReplayState(NamedTuple):
    """Ring buffers of all env rows.

    Attributes:
      data: a :class:`~dadac_jax.core.types.Transition` whose leaves are
        ``[N, C, ...]`` (row, slot).
      pos: int32 ``[N]``, the slot the next transition of each row goes to.
      count: int32 ``[N]``, transitions written to each row so far (not capped).
    """

    data: Transition
    pos: jax.Array
    count: jax.Array


class Replay(NamedTuple):
    """Pure replay functions and their static sizes.

    Attributes:
      init: ``init(example_transition) -> ReplayState`` (example unbatched).
      add: ``add(state, transitions) -> state``; leaves ``[N, ...]``: one time
        step for every row of ``state``.
      sample: ``sample(state, key, batch_size) -> Batch``: rows uniform over
        the rows in ``state``, start times uniform over each row's stored
        transitions; leaves ``[B, window, ...]`` plus ``mask [B, window]``.
      sample_segments: ``sample_segments(state, key, num_segments, length)
        -> Batch``: ``num_segments`` segments of ``length`` consecutive
        windows, each gathered once as ``length + window - 1`` consecutive
        transitions of one row (leaves ``[num_segments, length + window - 1,
        ...]``); rows and start times drawn as in ``sample``, so window ``i``
        of a segment starts ``i`` steps after the drawn time (it is masked
        where it runs past the newest transition).
        :func:`segment_windows` gives the windows.
      sample_indices: ``sample_indices(state, key, batch_size) -> (rows,
        starts)``, int32 ``[B]`` each (start = logical time).
      gather: ``gather(state, rows, starts, span=window) -> Batch`` for given
        indices: ``span`` consecutive transitions from each start.
      size: ``size(state) -> int32 [N]``, transitions currently stored per row.
      capacity_per_env, num_envs, window: ints.
    """

    init: Callable
    add: Callable
    sample: Callable
    sample_segments: Callable
    sample_indices: Callable
    gather: Callable
    size: Callable
    capacity_per_env: int
    num_envs: int
    window: int


def stored_dtype(dtype) -> np.dtype:
    """The dtype a leaf is stored as: float32, bool or int32."""
    dtype = np.dtype(dtype)
    if dtype == np.bool_:
        return np.dtype(np.bool_)
    if np.issubdtype(dtype, np.floating):
        return np.dtype(np.float32)
    if np.issubdtype(dtype, np.integer):
        return np.dtype(np.int32)
    raise ValueError(f"replay cannot store dtype {dtype}")


def _check_example(example) -> Transition:
    if not isinstance(example, Transition):
        raise TypeError(f"the example must be a dadac_jax.core.types.Transition, "
                        f"got {type(example).__name__}")
    return example


def make_replay(capacity_per_env: int, num_envs: int, window: int) -> Replay:
    """Builds the replay functions.

    Args:
      capacity_per_env: ring slots per env row ``C`` (>= ``window``).
      num_envs: env rows ``N`` (``init`` allocates that many; ``add`` and
        ``sample`` work on however many rows the state they get holds).
      window: transitions per sample (the learner's ``window``, ``K + 1``).
    """
    cap = check_int("capacity_per_env", capacity_per_env)
    n_envs = check_int("num_envs", num_envs)
    window = check_int("window", window)
    if cap < window:
        raise ValueError(f"capacity_per_env {cap} is smaller than the window {window}")

    def init(example: Transition) -> ReplayState:
        _check_example(example)
        data = jax.tree.map(
            lambda x: jnp.zeros((n_envs, cap) + tuple(np.shape(x)),
                                stored_dtype(jnp.result_type(x))),
            example)
        return ReplayState(data=data, pos=jnp.zeros((n_envs,), jnp.int32),
                           count=jnp.zeros((n_envs,), jnp.int32))

    def add(state: ReplayState, transitions: Transition) -> ReplayState:
        rows = state.pos.shape[0]
        leaves = jax.tree.leaves(transitions)
        if jax.tree.structure(transitions) != jax.tree.structure(state.data):
            raise ValueError("transitions must have the structure of the example transition "
                             f"(same extras): {jax.tree.structure(transitions)} vs "
                             f"{jax.tree.structure(state.data)}")
        for x, d in zip(leaves, jax.tree.leaves(state.data)):
            if tuple(x.shape) != (rows,) + tuple(d.shape[2:]):
                raise ValueError(f"a transition leaf has shape {tuple(x.shape)}, expected "
                                 f"{(rows,) + tuple(d.shape[2:])} "
                                 f"(one step for each of {rows} rows)")
        idx = jnp.arange(rows)
        data = jax.tree.map(lambda d, x: d.at[idx, state.pos].set(x.astype(d.dtype)),
                            state.data, transitions)
        return ReplayState(data=data, pos=(state.pos + 1) % cap, count=state.count + 1)

    def size(state: ReplayState) -> jax.Array:
        return jnp.minimum(state.count, cap)

    def sample_indices(state: ReplayState, key: jax.Array, batch_size: int):
        rows = state.pos.shape[0]
        k_row, k_start = jax.random.split(key)
        row = jax.random.randint(k_row, (batch_size,), 0, rows, dtype=jnp.int32)
        n = state.count[row]
        lo = jnp.maximum(n - cap, 0)
        start = jax.random.randint(k_start, (batch_size,), lo, jnp.maximum(n, lo + 1),
                                   dtype=jnp.int32)
        return row, start

    def gather(state: ReplayState, row: jax.Array, start: jax.Array, span: int = window) -> Batch:
        times = start[:, None] + jnp.arange(span, dtype=jnp.int32)[None, :]  # [B, span]
        slot = times % cap
        mask = times < state.count[row][:, None]
        d = jax.tree.map(lambda x: x[row[:, None], slot], state.data)
        return Batch(obs=d.obs, action=d.action, reward=d.reward, next_obs=d.next_obs,
                     terminated=d.terminated, truncated=d.truncated, mask=mask, extras=d.extras)

    def sample(state: ReplayState, key: jax.Array, batch_size: int) -> Batch:
        batch_size = check_int("batch_size", batch_size)
        row, start = sample_indices(state, key, batch_size)
        return gather(state, row, start)

    def sample_segments(state: ReplayState, key: jax.Array, num_segments: int,
                        length: int) -> Batch:
        num_segments = check_int("num_segments", num_segments)
        span = check_int("length", length) + window - 1
        if span > cap:
            raise ValueError(f"segments of {length} windows span {span} transitions, more than "
                             f"the {cap} slots per env row")
        row, start = sample_indices(state, key, num_segments)
        return gather(state, row, start, span)

    return Replay(init=init, add=add, sample=sample, sample_segments=sample_segments,
                  sample_indices=sample_indices, gather=gather, size=size,
                  capacity_per_env=cap, num_envs=n_envs, window=window)


def windows_of_positions(x: jax.Array, length: int, window: int) -> jax.Array:
    """Per-position values of segments, ``[N, length + window - 1, ...]``, as
    the values of their windows, ``[N * length, window, ...]``: window
    ``n * length + i`` holds positions ``i .. i + window - 1`` of segment ``n``."""
    if x.shape[1] != length + window - 1:
        raise ValueError(f"segments of {length} windows of {window} hold {length + window - 1} "
                         f"positions, got {x.shape[1]}")
    idx = np.arange(length)[:, None] + np.arange(window)[None, :]  # [L, W], static
    return x[:, idx].reshape((x.shape[0] * length, window) + x.shape[2:])


def segment_windows(segments: Batch, window: int) -> Batch:
    """The windows of a batch of segments (``Replay.sample_segments``): a
    :class:`~dadac_jax.core.types.Batch` of ``N * L`` windows of ``window``
    transitions, ``L = positions - window + 1`` (see :func:`windows_of_positions`)."""
    length = segments.reward.shape[1] - window + 1
    if length < 1:
        raise ValueError(f"segments of {segments.reward.shape[1]} positions are shorter than "
                         f"the window {window}")
    return jax.tree.map(lambda x: windows_of_positions(x, length, window), segments)
