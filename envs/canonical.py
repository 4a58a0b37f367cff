"""Fixed leaf dtypes for env states: :func:`canonicalize`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["canonicalize"]


def _canonical_leaf(x):
    x = jnp.asarray(x)
    dt = x.dtype
    if jnp.issubdtype(dt, jnp.floating):
        target = jnp.float32
    elif jnp.issubdtype(dt, jnp.bool_):
        target = jnp.bool_
    elif jnp.issubdtype(dt, jnp.unsignedinteger):
        target = jnp.uint32
    elif jnp.issubdtype(dt, jnp.integer):
        target = jnp.int32
    else:  # PRNG key arrays and anything exotic: leave as is
        return x
    # convert_element_type also drops weak types, so reset and step agree.
    return lax.convert_element_type(x, target)


def canonicalize(tree):
    """Casts every leaf to a fixed dtype (float32/int32/uint32/bool), not weak.

    Brax envs return e.g. a strong float32 ``done`` from ``reset`` and a weak
    one from ``step``; a jitted step fed its own output would then compile
    twice. Casting both to the same types makes the pytrees identical.
    Also rebuilds every container, so in-place ``dict`` updates made by
    wrapped envs (``state.info[...] = ...``) cannot reach the caller's copy.
    """
    return jax.tree.map(_canonical_leaf, tree)
