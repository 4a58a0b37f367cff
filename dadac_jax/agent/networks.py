"""Actor and critic networks (flax linen).

* :class:`TanhGaussianActor`: ``obs -> (mean, log_std)`` of a diagonal Gaussian
  over pre-squash actions; the action is ``tanh(u)``, ``u ~ N(mean, std)``.
  :func:`action_from_noise` maps standard-normal noise to a reparameterised
  action with its log-prob, including the tanh change of variables
  ``log pi(a) = log N(u) - sum_i log(1 - tanh(u_i)^2)``, computed stably as
  ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))`` (distrax's Tanh).
* :class:`TwinCritic`: two independent heads evaluated in one call (their
  parameters stacked on a leading axis of size 2, via ``nn.vmap``). Each head
  is an MLP on ``concat(obs, action)`` (the first layer split into an obs and
  an action matmul, same function) with either an expected-value output
  ``Q`` or a Gaussian return distribution ``(mean, std)``,
  ``std = softplus(raw) + min_std``.

Defaults follow the paper: 3 x 256 hidden units, GELU (the tanh
approximation; ``activation="gelu_exact"`` is the exact GELU the authors'
PyTorch code uses), linear output. All modules accept any number of leading
batch axes.

``matmul_dtype`` (every module): the dtype the dense layers' matmul operands
are rounded to, ``"float32"`` (default, exact float32) or ``"bfloat16"``
(mixed precision: inputs and kernels rounded to bfloat16, products
accumulated and returned in float32; parameters, biases, activations and
everything else stay float32).
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple, Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

__all__ = [
    "ACTIVATIONS",
    "MATMUL_DTYPES",
    "dense_dot_general",
    "get_activation",
    "MLP",
    "TanhGaussianActor",
    "CriticOutput",
    "CriticHead",
    "TwinCritic",
    "action_from_noise",
    "deterministic_action",
]

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    # flax's default tanh approximation, torch's nn.GELU(approximate="tanh").
    # The authors' code and DSAC-T use torch's default nn.GELU(), the exact
    # x * Phi(x): that is "gelu_exact" (the ``official`` preset's choice).
    "gelu": nn.gelu,
    "gelu_exact": lambda x: nn.gelu(x, approximate=False),
    "relu": nn.relu,
    "elu": nn.elu,
    "silu": nn.silu,
    "tanh": jnp.tanh,
}


MATMUL_DTYPES = ("float32", "bfloat16")


def dense_dot_general(matmul_dtype: str = "float32") -> Optional[Callable]:
    """The ``dot_general`` a dense layer uses for ``matmul_dtype`` (None: float32).

    For ``"bfloat16"``: ``y = dot(round_bf16(x), round_bf16(W))`` accumulated
    in float32 (``preferred_element_type``), so only the operands lose
    precision (8 mantissa bits), not the sum.
    """
    if matmul_dtype not in MATMUL_DTYPES:
        raise ValueError(f"unknown matmul_dtype {matmul_dtype!r}; valid: {list(MATMUL_DTYPES)}")
    if matmul_dtype == "float32":
        return None
    dtype = jnp.dtype(matmul_dtype)

    def dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
        del preferred_element_type  # always accumulate and return float32
        return jax.lax.dot_general(lhs.astype(dtype), rhs.astype(dtype), dimension_numbers,
                                   precision=precision, preferred_element_type=jnp.float32)

    return dot_general


def get_activation(name: str) -> Callable[[jax.Array], jax.Array]:
    """The activation function registered as ``name`` in :data:`ACTIVATIONS`."""
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; valid: {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]


class MLP(nn.Module):
    """Dense layers with an activation between them and a linear output."""

    hidden_sizes: Sequence[int]
    out_size: int
    activation: str = "gelu"
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = get_activation(self.activation)
        dot = dense_dot_general(self.matmul_dtype)
        for i, width in enumerate(self.hidden_sizes):
            x = act(nn.Dense(width, dot_general=dot, name=f"hidden_{i}")(x))
        return nn.Dense(self.out_size, dot_general=dot, name="out")(x)


class TanhGaussianActor(nn.Module):
    """``obs [..., O] -> (mean [..., A], log_std [..., A])`` before the tanh.

    ``log_std`` is clipped to ``[log_std_min, log_std_max]``.
    """

    action_size: int
    hidden_sizes: Sequence[int] = (256, 256, 256)
    activation: str = "gelu"
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array) -> Tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden_sizes, 2 * self.action_size, self.activation, self.matmul_dtype,
                  name="mlp")(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


def action_from_noise(mean: jax.Array, log_std: jax.Array,
                      noise: jax.Array) -> Tuple[jax.Array, jax.Array]:
    """``a = tanh(u)``, ``u = mean + std * noise``, and ``log pi(a)`` ``[...]``.

    The reparameterised action from standard-normal noise given (so a caller
    can draw all noise of an update in one call), with the tanh change of
    variables ``log pi(a) = log N(u; mean, std) - sum_i log(1 - tanh(u_i)^2)``;
    the log-prob is evaluated at the pre-squash ``u`` (no ``atanh``), so it
    stays finite when ``a`` rounds to +-1.
    """
    u = mean + jnp.exp(log_std) * noise
    # log N(u; mean, std) from the noise directly (same value, fewer ops).
    base_log_prob = jnp.sum(-0.5 * noise ** 2 - log_std - _HALF_LOG_2PI, axis=-1)
    action = jnp.tanh(u)
    log_det = 2 * (jnp.log(2) - u - jax.nn.softplus(-2 * u))  # log(1 - tanh(u)^2), stable
    return action, base_log_prob - jnp.sum(log_det, axis=-1)


def deterministic_action(mean: jax.Array) -> jax.Array:
    """The squashed mean ``tanh(mean)`` (evaluation action)."""
    return jnp.tanh(mean)


class CriticOutput(NamedTuple):
    """Twin critic outputs, each ``[2, ...]`` (head axis first).

    ``std`` is None for expected-value critics.
    """

    mean: jax.Array
    std: Optional[jax.Array]


class CriticHead(nn.Module):
    """One head: ``(obs, action) -> Q`` or ``(mean, std)`` of the return; with
    an empty action (``[..., 0]``) a state value ``V(obs)``."""

    hidden_sizes: Sequence[int] = (256, 256, 256)
    activation: str = "gelu"
    distributional: bool = False
    min_std: float = 1e-3
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array):
        # First layer on concat(obs, action), written as two matmuls: the same
        # function, but the actor's gradient through the critic then only
        # computes the [.., A] action part of the input gradient, not [.., O + A].
        act = get_activation(self.activation)
        width = self.hidden_sizes[0]
        dot = dense_dot_general(self.matmul_dtype)
        x = nn.Dense(width, dot_general=dot, name="obs_in")(obs)
        if action.shape[-1]:  # an empty action: a state value (DCAC)
            x = x + nn.Dense(width, use_bias=False, dot_general=dot, name="action_in")(action)
        x = act(x)
        out = MLP(self.hidden_sizes[1:], 2 if self.distributional else 1, self.activation,
                  self.matmul_dtype, name="mlp")(x)
        if not self.distributional:
            return out[..., 0], None
        return out[..., 0], jax.nn.softplus(out[..., 1]) + self.min_std


class TwinCritic(nn.Module):
    """Two independent :class:`CriticHead` s; returns :class:`CriticOutput`."""

    hidden_sizes: Sequence[int] = (256, 256, 256)
    activation: str = "gelu"
    distributional: bool = False
    min_std: float = 1e-3
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> CriticOutput:
        heads = nn.vmap(
            CriticHead,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=2,
        )(self.hidden_sizes, self.activation, self.distributional, self.min_std,
          self.matmul_dtype, name="heads")
        mean, std = heads(obs, action)
        return CriticOutput(mean, std)
