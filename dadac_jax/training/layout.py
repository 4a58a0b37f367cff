"""Where a training state lives: the data-parallel mesh and shardings.

Environment and replay rows split over devices along the env axis (each
device steps its envs and gathers its samples; XLA all-reduces the
gradients), or whole seeds per device; everything else replicated.
"""

from __future__ import annotations

import jax
import numpy as np

from dadac_jax.config import TrainConfig
from dadac_jax.core.errors import ConfigError, option
from dadac_jax.training.programs import TrainState

__all__ = ["make_mesh", "shardings"]


def make_mesh(config: TrainConfig, devices=None) -> jax.sharding.Mesh:
    """A 1-D mesh over the devices for data parallelism, as ``config.layout`` says.

    The axis is ``"env"`` (env and replay rows split over devices) or
    ``"seed"`` (whole seeds per device). ``layout="env"`` / ``"seed"`` use
    every device and need ``num_envs`` / ``seeds`` to be a multiple of their
    count; ``"auto"`` takes env where ``num_envs`` divides over the devices,
    else seed where ``seeds`` does, else (one process) the largest device
    count that divides. Under ``jax.distributed`` every process's devices
    are in the mesh (a process left out could not take part), so there the
    mesh always spans them all. Default devices: ``jax.devices()`` (every
    process's under ``jax.distributed``). Raises ConfigError, with the
    figures, for a layout that does not divide.
    """
    devices = list(devices if devices is not None else jax.devices())
    n = len(devices)
    counts = {"env": config.num_envs, "seed": config.seeds}
    processes = len({d.process_index for d in devices})
    where = f"{n} devices" + (f" of {processes} processes" if processes > 1 else "")
    if config.layout != "auto":
        axis = config.layout
        if counts[axis] % n:
            name = "num_envs" if axis == "env" else "seeds"
            raise ConfigError(f"{option('layout', repr(axis), axis)} splits {name} over {where}: "
                              f"{option(name, str(counts[axis]), str(counts[axis]))} is not a "
                              f"multiple of {n}")
        return jax.sharding.Mesh(np.array(devices), (axis,))
    for d in (range(n, 0, -1) if processes == 1 else (n,)):
        for axis in ("env", "seed"):
            if counts[axis] % d == 0:
                return jax.sharding.Mesh(np.array(devices[:d]), (axis,))
    raise ConfigError(f"this run spans {where}, and neither "
                      f"{option('num_envs', str(config.num_envs), str(config.num_envs))} nor "
                      f"{option('seeds', str(config.seeds), str(config.seeds))} is a multiple of "
                      f"{n}: give one that is (the env or the seed layout)")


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


