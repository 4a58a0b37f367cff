"""Checkpoints: round trip, zero-size leaves, atomic commit, retention, config checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dadac_jax.runfiles import checkpoint


def tree():
    return {"w": jnp.arange(6.0).reshape(2, 3), "empty": jnp.zeros((4, 0), jnp.float32),
            "key": jax.random.PRNGKey(3), "n": jnp.int32(7), "flag": jnp.array([True, False])}


def test_round_trip_keeps_values_dtypes_and_zero_size_leaves(tmp_path):
    t = tree()
    checkpoint.save(tmp_path, 10, t, {"config": {"a": 1}})
    r = checkpoint.restore(tmp_path, 10, t)
    for a, b in zip(jax.tree.leaves(t), jax.tree.leaves(r)):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    record = checkpoint.verify(tmp_path, 10)
    assert record["config"] == {"a": 1} and record["step"] == 10
    assert record["files"] and all(len(f["sha256"]) == 64 for f in record["files"].values())


def test_only_committed_checkpoints_count_and_old_ones_are_pruned(tmp_path):
    for step in (1, 2, 3):
        checkpoint.save(tmp_path, step, tree(), {"config": {}}, keep=2)
    assert checkpoint.list_steps(tmp_path) == [2, 3]
    (tmp_path / "step_9").mkdir()  # an interrupted save: data folder without its record
    assert checkpoint.latest(tmp_path) == 3
    checkpoint.save(tmp_path, 4, tree(), {"config": {}}, keep=2)
    assert not (tmp_path / "step_9").exists()  # the next save clears it away


def test_incompatible_config_names_every_difference():
    saved = {"env": "hopper", "learner": {"algo": "dadac", "hidden_sizes": [256, 256]},
             "total_steps": 100}
    current = {"env": "humanoid", "learner": {"algo": "sac", "hidden_sizes": (256, 256)},
               "total_steps": 500}
    with pytest.raises(checkpoint.IncompatibleCheckpoint) as e:
        checkpoint.check_compatible(saved, current, path="ckpt")
    msg = str(e.value)
    assert "env: checkpoint has 'hopper', this run has 'humanoid'" in msg
    assert "learner.algo" in msg and "hidden_sizes" not in msg and "total_steps" not in msg
    checkpoint.check_compatible(saved, dict(saved, total_steps=10**6))  # budgets may change


def test_checkpoint_older_than_a_config_field_means_its_default():
    saved = {"env": "hopper", "learner": {"algo": "dadac"}}  # before matmul_dtype existed
    checkpoint.check_compatible(saved, {"env": "hopper", "learner": {"algo": "dadac",
                                                                     "matmul_dtype": "float32"}})
    with pytest.raises(checkpoint.IncompatibleCheckpoint, match="matmul_dtype: checkpoint has "
                                                                 "'float32', this run has 'bfloat16'"):
        checkpoint.check_compatible(saved, {"env": "hopper", "learner": {
            "algo": "dadac", "matmul_dtype": "bfloat16"}})
