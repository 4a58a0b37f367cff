"""What a run's arrays need in memory, and the refusal of a run that cannot fit.

Computed from shapes only (``jax.eval_shape`` or a stored program's record),
before anything is allocated or compiled.
"""

from __future__ import annotations

import math
import os

import jax
import numpy as np

from dadac_jax.config import TrainConfig
from dadac_jax.core.errors import MemoryLimitError, option
from dadac_jax.training.programs import Components, TrainState

__all__ = ["memory_estimate", "total_memory_bytes", "check_memory"]


def _nbytes(tree) -> int:
    return sum(math.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def _bytes_per_transition(config: TrainConfig, state_shape: TrainState) -> int:
    return _nbytes(state_shape.replay.data) // (config.seeds * config.num_envs * config.replay_per_env)


def memory_estimate(c: Components, state_shape: TrainState) -> dict:
    """Bytes of every allocation that grows with the config, by what it is.

    ``state_shape`` is the training state's pytree of shapes (from
    ``jax.eval_shape`` or a stored program: nothing is allocated). Two
    states are alive at once (the trainer keeps the last completed chunk's
    while the next runs); beside them the learner's sampled ``[B, W]``
    windows and the evaluation envs of every seed.
    """
    config = c.config
    s, n = config.seeds, config.num_envs
    per_env = _nbytes(state_shape.env) // (s * n)
    return {
        "training state x2 (replay, env delay queues, learner)": 2 * _nbytes(state_shape),
        "sampled windows": s * _sampled_transitions(config.learner, c.learner.window)
        * _bytes_per_transition(config, state_shape),
        "evaluation envs": s * config.eval_episodes * per_env if config.eval_every else 0,
    }


def _sampled_transitions(learner_config, window: int) -> int:
    """Transitions an update gathers: ``B`` windows of ``W``, and with segments
    also the ``B / L`` segments of ``L + W - 1`` they are cut from."""
    b, length = learner_config.batch_size, learner_config.segment_length
    return b * window + (b // length * (length + window - 1) if length > 1 else 0)


def total_memory_bytes() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return 0


def _process_share(state_shape: TrainState, mesh) -> float:
    """The fraction of the training state's bytes that this process holds on
    ``mesh`` (its devices' shards, a replicated leaf once per device)."""
    from dadac_jax.training.layout import shardings

    mine = [d for d in mesh.devices.flat if d.process_index == jax.process_index()]
    held = sum(math.prod(sh.shard_shape(x.shape)) * np.dtype(x.dtype).itemsize * len(mine)
               for x, sh in zip(jax.tree.leaves(state_shape),
                                jax.tree.leaves(shardings(state_shape, mesh))))
    return held / max(1, _nbytes(state_shape))


def check_memory(c: Components, state_shape: TrainState, fraction: float = 0.7, mesh=None) -> None:
    """Refuses, with the figures, a run whose arrays cannot fit in memory.

    The budget is ``fraction`` of physical memory (the rest is for XLA's
    temporaries, the program and a checkpoint's host copy). Under
    ``jax.distributed`` (a ``mesh`` over several processes) each process
    needs its share of the state, and the processes on one machine share its
    memory. Raises :class:`~dadac_jax.core.errors.MemoryLimitError`.
    """
    parts = memory_estimate(c, state_shape)
    where = ""
    if mesh is not None and len({d.process_index for d in mesh.devices.flat}) > 1:
        from dadac_jax.training import distributed

        here = distributed.processes_on_this_host()
        share = _process_share(state_shape, mesh) * here
        parts = {k: int(v * share) for k, v in parts.items()}
        where = f" ({here} of the run's processes on this machine, their share of the state)"
    need, have = sum(parts.values()), total_memory_bytes()
    if have and need > fraction * have:
        config = c.config
        detail = ", ".join(f"{k} {v / 2**30:.2f} GiB" for k, v in parts.items())
        raise MemoryLimitError(
            f"this run needs {need / 2**30:.1f} GiB{where} ({detail}; replay "
            f"{_bytes_per_transition(config, state_shape)} B/transition "
            f"x {config.replay_per_env} x {config.num_envs} envs x {config.seeds} seeds) but this "
            f"machine has {have / 2**30:.1f} GiB ({fraction:.0%} usable): lower "
            f"{option('replay_size')}, {option('seeds')}, {option('num_envs')} or "
            f"{option('total_steps')}")
