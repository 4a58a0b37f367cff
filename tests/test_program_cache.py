"""The program store: a read-back program computes exactly what tracing gives;
the key follows everything a program depends on; damage and misuse are caught."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dadac_jax import program_cache, train
from dadac_jax.learner import LearnerConfig


def tiny(**changes):
    learner = LearnerConfig(hidden_sizes=(16, 16), batch_size=8)
    base = train.TrainConfig(env="point", obs_delay="uniform:0:2", learner=learner, num_envs=2,
                             total_steps=200, warmup_steps=20, replay_size=400, chunk_steps=20,
                             eval_every=0)
    return dataclasses.replace(base, **changes)


def run(progs, chunks=3):
    state = progs.init()
    out = []
    for _ in range(chunks):
        state, m = progs.run_chunk(state)
        out.append(jax.device_get(m))
    return jax.device_get(state), out


def assert_same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_read_back_programs_equal_traced_ones_bitwise(tmp_path):
    config = tiny()
    plain = train.compile_programs(config, store_dir=None)
    first = train.compile_programs(config, store_dir=tmp_path)    # traces, exports, stores
    second = train.compile_programs(config, store_dir=tmp_path)   # reads back: no tracing
    assert (plain.stored, first.stored, second.stored) == (False, False, True)
    assert len(list(tmp_path.iterdir())) == 1
    reference = run(plain)
    assert_same(run(first), reference)
    assert_same(run(second), reference)
    # evaluation through the store, read back too
    key = jax.random.PRNGKey(3)
    state = plain.init()
    want = plain.evaluate(state.learner, key)
    np.testing.assert_array_equal(second.evaluate(second.init().learner, key), want)
    assert (tmp_path / next(tmp_path.iterdir()).name / "evaluate.jaxexport").is_file()


def test_key_follows_config_flags_and_devices(monkeypatch):
    d = tiny().to_dict()
    k = program_cache.program_key(d)
    assert program_cache.program_key(d) == k
    assert program_cache.program_key(tiny(seed=1).to_dict()) != k
    assert program_cache.program_key(tiny(chunk_steps=40).to_dict()) != k
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=true")
    assert program_cache.program_key(d) != k
    monkeypatch.delenv("XLA_FLAGS")
    monkeypatch.setattr(program_cache, "source_digest", lambda: "edited source")
    assert program_cache.program_key(d) != k
    monkeypatch.undo()
    assert program_cache.program_key(d, devices=[]) != k


def test_damaged_entry_is_rebuilt_with_a_warning(tmp_path):
    store = program_cache.ProgramStore(tmp_path, {"what": "double"})
    f = store.function("double", lambda x: {"y": 2 * x["a"]},
                       lambda: ({"a": jax.ShapeDtypeStruct((3,), jnp.float32)},))
    assert not f.from_store and f.out_shape["y"].shape == (3,)
    (store.path / "double.jaxexport").write_bytes(b"not a program")
    with pytest.warns(UserWarning, match="unreadable"):
        g = store.function("double", lambda x: {"y": 2 * x["a"]},
                           lambda: ({"a": jax.ShapeDtypeStruct((3,), jnp.float32)},))
    assert not g.from_store
    h = store.function("double", None, None)  # read back: neither fn nor shapes needed
    assert h.from_store
    np.testing.assert_array_equal(h({"a": jnp.arange(3.0)})["y"], [0.0, 2.0, 4.0])
    with pytest.raises(ValueError, match="structured as"):
        h({"b": jnp.arange(3.0)})


def test_store_not_used_for_an_env_object_or_without_a_directory(tmp_path):
    from envs import make
    config = tiny()
    progs = train.compile_programs(config, env=make("point", obs_delay="uniform:0:2"),
                                   store_dir=tmp_path)
    assert not progs.stored and not any(tmp_path.iterdir())
