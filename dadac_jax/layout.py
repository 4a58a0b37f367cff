"""Where a training state lives: the data-parallel mesh and shardings.

Environment and replay rows split over devices along the env axis (each
device steps its envs and gathers its samples; XLA all-reduces the
gradients), or whole seeds per device; everything else replicated.
"""

from __future__ import annotations

import jax
import numpy as np

from dadac_jax.config import TrainConfig
from dadac_jax.programs import TrainState

__all__ = ["make_mesh", "shardings"]


def make_mesh(config: TrainConfig, devices=None) -> jax.sharding.Mesh:
    """A 1-D mesh over the devices for data parallelism.

    The axis is ``"env"`` (env and replay rows split over devices) when
    ``num_envs`` divides over them, else ``"seed"`` (whole seeds per device)
    when ``seeds`` does; it uses the largest device count that divides.
    Default devices: ``jax.devices()`` (all hosts' under ``jax.distributed``).
    """
    devices = list(devices if devices is not None else jax.devices())
    for d in range(len(devices), 0, -1):
        for axis, count in (("env", config.num_envs), ("seed", config.seeds)):
            if count % d == 0:
                return jax.sharding.Mesh(np.array(devices[:d]), (axis,))


def shardings(state_shape: TrainState, mesh: jax.sharding.Mesh) -> TrainState:
    """The data-parallel layout of a :class:`TrainState` on ``mesh``.

    On an ``"env"`` mesh, env and replay rows (their axis 1, after the seed
    axis) are split over devices and the learner replicated: each device
    steps its envs and gathers its samples (sampling is stratified over
    rows) and XLA all-reduces the gradients. On a ``"seed"`` mesh every
    per-seed leaf is split on its seed axis (axis 0). Counters replicated,
    and so is the delay estimate on an ``"env"`` mesh (its counts are sums
    over every device's envs).
    """
    P = jax.sharding.PartitionSpec
    rep = jax.sharding.NamedSharding(mesh, P())
    # Zero-size leaves (an MJX model's empty fields, an empty action history)
    # stay replicated: XLA hands them back unsharded whatever was asked.
    if mesh.axis_names == ("seed",):
        seeds = jax.sharding.NamedSharding(mesh, P("seed"))
        split = lambda tree: jax.tree.map(lambda x: seeds if x.size else rep, tree)  # noqa: E731
        return TrainState(learner=split(state_shape.learner), replay=split(state_shape.replay),
                          env=split(state_shape.env), key=seeds, ep_return=seeds,
                          ep_length=seeds, step=rep, updates=rep,
                          delay_estimate=split(state_shape.delay_estimate))
    rows = jax.sharding.NamedSharding(mesh, P(None, "env"))
    per_row = lambda tree: jax.tree.map(lambda x: rows if x.ndim >= 2 and x.size else rep, tree)  # noqa: E731
    rep_tree = lambda tree: jax.tree.map(lambda _: rep, tree)  # noqa: E731
    return TrainState(
        learner=rep_tree(state_shape.learner), replay=per_row(state_shape.replay),
        env=per_row(state_shape.env), key=rep, ep_return=rows, ep_length=rows,
        step=rep, updates=rep, delay_estimate=rep_tree(state_shape.delay_estimate))


