"""Networks: the bfloat16 mixed-precision matmul against a plain numpy reference."""

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from dadac_jax.agent.networks import MLP, TwinCritic, dense_dot_general


def _round_bf16(x):
    return np.asarray(x, np.float32).astype(ml_dtypes.bfloat16).astype(np.float64)


def _gelu_tanh(x):
    return 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x ** 3)))


def _mlp_reference(params, x, round_operands):
    r = _round_bf16 if round_operands else (lambda v: np.asarray(v, np.float64))
    p = params["params"]
    h = np.asarray(x, np.float64)
    for name in ("hidden_0", "hidden_1"):
        h = _gelu_tanh(r(h) @ r(p[name]["kernel"]) + np.asarray(p[name]["bias"], np.float64))
    return r(h) @ r(p["out"]["kernel"]) + np.asarray(p["out"]["bias"], np.float64)


@pytest.mark.parametrize("matmul_dtype", ["float32", "bfloat16"])
def test_mlp_rounds_only_the_matmul_operands(matmul_dtype):
    net = MLP((32, 32), 3, "gelu", matmul_dtype)
    x = jax.random.normal(jax.random.key(0), (16, 40))
    params = net.init(jax.random.key(1), x)
    assert all(v.dtype == jnp.float32 for v in jax.tree.leaves(params))
    y = net.apply(params, x)
    assert y.dtype == jnp.float32
    bf16 = matmul_dtype == "bfloat16"
    np.testing.assert_allclose(y, _mlp_reference(params, x, bf16), rtol=1e-5, atol=1e-5)
    # the two references are far apart compared with that tolerance: the
    # test tells the modes apart
    other = _mlp_reference(params, x, not bf16)
    assert np.max(np.abs(np.asarray(y, np.float64) - other)) > 1e-3


def test_bfloat16_gradients_are_float32_and_close():
    obs = jax.random.normal(jax.random.key(0), (64, 10))
    act = jax.random.uniform(jax.random.key(1), (64, 3), minval=-1, maxval=1)
    grads = {}
    for dt in ("float32", "bfloat16"):
        critic = TwinCritic((32, 32), "gelu", True, 1e-3, matmul_dtype=dt)
        params = critic.init(jax.random.key(2), obs, act)
        loss = lambda p: jnp.sum(critic.apply(p, obs, act).mean ** 2)  # noqa: E731
        grads[dt] = jax.grad(loss)(params)
    for g32, g16 in zip(jax.tree.leaves(grads["float32"]), jax.tree.leaves(grads["bfloat16"])):
        assert g16.dtype == jnp.float32
        np.testing.assert_allclose(g16, g32, rtol=0.1, atol=0.05 * float(jnp.max(jnp.abs(g32))))


def test_unknown_matmul_dtype_is_refused():
    with pytest.raises(ValueError, match="'float16'"):
        dense_dot_general("float16")
