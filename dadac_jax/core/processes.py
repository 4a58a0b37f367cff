"""Which process this is, among the processes of one run (JAX's multi-controller runtime).

In one process (no ``jax.distributed.initialize``) this is process 0 of 1 and
:func:`barrier` returns at once. Starting the runtime and the agreements built
on it are :mod:`dadac_jax.training.distributed`'s.
"""

from __future__ import annotations

import jax

__all__ = ["process_count", "process_index", "is_primary", "barrier"]


def process_count() -> int:
    return jax.process_count()


def process_index() -> int:
    return jax.process_index()


def is_primary() -> bool:
    """Whether this is process 0, the one that writes a run's files."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Waits until every process has reached ``barrier(name)`` (no-op in one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
