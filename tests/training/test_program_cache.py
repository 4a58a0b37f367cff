"""The program store: a read-back program computes exactly what tracing gives;
the key follows everything a program depends on; damage and misuse are caught,
rebuilt with a warning, and nothing read from the store runs code."""

import dataclasses
import json
import os
import pickle
import shutil
import stat
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dadac_jax.training import compile_cache, program_cache, trainer as train
from dadac_jax.agent.learner_config import LearnerConfig

pytestmark = pytest.mark.xdist_group("test_program_cache")  # one xdist worker computes its module fixtures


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


@pytest.mark.slow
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
    monkeypatch.undo()  # this process's XLA_FLAGS again
    assert program_cache.program_key(d) == k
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
    with pytest.warns(UserWarning, match="double.jaxexport unreadable"):
        g = store.function("double", lambda x: {"y": 2 * x["a"]},
                           lambda: ({"a": jax.ShapeDtypeStruct((3,), jnp.float32)},))
    assert not g.from_store
    h = store.function("double", None, None)  # read back: neither fn nor shapes needed
    assert h.from_store
    np.testing.assert_array_equal(h({"a": jnp.arange(3.0)})["y"], [0.0, 2.0, 4.0])
    with pytest.raises(ValueError, match="structured as"):
        h({"b": jnp.arange(3.0)})


@pytest.mark.slow
def test_store_not_used_for_an_env_object_or_without_a_directory(tmp_path):
    from dadac_envs import make
    config = tiny()
    progs = train.compile_programs(config, env=make("point", obs_delay="uniform:0:2"),
                                   store_dir=tmp_path)
    assert not progs.stored and not any(tmp_path.iterdir())


# --- a cache that runs no code, and heals -------------------------------------------------

KEY = jax.random.PRNGKey(3)


def outcome(progs, chunks=2):
    """A start's results: the state and metrics after ``chunks`` chunks, and an evaluation."""
    state, metrics = progs.init(), []
    for _ in range(chunks):
        state, m = progs.run_chunk(state)
        metrics.append(m)
    return jax.device_get((state, metrics, progs.evaluate(state.learner, KEY)))


@pytest.fixture(scope="module")
def reference():
    return outcome(train.compile_programs(tiny(), store_dir=None))


@pytest.fixture(scope="module")
def populated(tmp_path_factory):
    """A program store directory holding every entry of ``tiny()`` (evaluate included)."""
    store_dir = tmp_path_factory.mktemp("populated") / "programs"
    outcome(train.compile_programs(tiny(), store_dir=store_dir))
    return store_dir


def copy_of(populated, tmp_path):
    """A private copy of the populated store, and its one entry directory."""
    store_dir = tmp_path / "programs"
    shutil.copytree(populated, store_dir)
    return store_dir, next(store_dir.iterdir())


def store_warnings(record):
    return [str(w.message) for w in record if "program store" in str(w.message)]


def start_cleanly(store_dir):
    """A start that must read everything back with no warning from the store."""
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        progs = train.compile_programs(tiny(), store_dir=store_dir)
        got = outcome(progs)
    assert store_warnings(record) == []
    assert progs.stored
    return got


class Plant:
    """Unpickling this creates the file ``path``: what a planted payload could do."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.mark.slow
def test_planted_pickles_run_nothing(tmp_path, populated, reference):
    store_dir, entry = copy_of(populated, tmp_path)
    probe = tmp_path / "probe"
    pickle.loads(pickle.dumps(Plant(probe)))
    assert probe.exists()  # the payload is live: unpickling it would leave a marker
    marker = tmp_path / "MARKER"
    files = sorted(p.name for p in entry.iterdir())
    assert files == sorted([f"{n}.{ext}" for n in ("init", "run_chunk", "evaluate")
                            for ext in ("jaxexport", "trees.json")] + ["meta.json"])
    for name in files + [f"{n}.trees.pkl" for n in ("init", "run_chunk", "evaluate")]:
        (entry / name).write_bytes(pickle.dumps(Plant(marker)))  # and the old layout's names
    with pytest.warns(UserWarning) as record:
        progs = train.compile_programs(tiny(), store_dir=store_dir)
        got = outcome(progs)
    assert not marker.exists()
    assert not progs.stored
    messages = store_warnings(record)
    for name in ("meta.json", "init.jaxexport", "run_chunk.jaxexport", "evaluate.jaxexport"):
        assert any(name in m for m in messages), (name, messages)
    assert_same(got, reference)
    assert_same(start_cleanly(store_dir), reference)
    assert not marker.exists()


@pytest.mark.slow
@pytest.mark.parametrize("suffixes, source, target, match", [
    ((".jaxexport",), "run_chunk", "init", r"init.jaxexport unreadable \(it is not the program"),
    ((".jaxexport", ".trees.json"), "evaluate", "run_chunk", "run_chunk.jaxexport does not match"),
    ((".jaxexport", ".trees.json"), "run_chunk", "evaluate", "evaluate.jaxexport does not match"),
], ids=["program-only", "whole-entry", "whole-entry-evaluate"])
def test_swapped_entry_is_rebuilt_then_reads_back(tmp_path, populated, reference, suffixes,
                                                  source, target, match):
    store_dir, entry = copy_of(populated, tmp_path)
    for suffix in suffixes:
        shutil.copyfile(entry / f"{source}{suffix}", entry / f"{target}{suffix}")
    with pytest.warns(UserWarning, match=match):
        progs = train.compile_programs(tiny(), store_dir=store_dir)
        got = outcome(progs)
    assert_same(got, reference)
    assert_same(start_cleanly(store_dir), reference)


@pytest.mark.parametrize("text", ['{"obs_size": "4"}', '{"obs_size": -4}', '{"obs_size": 0}',
                                  '{"obs_size": 4.0}', '{"obs_size": true}', '{"obs_size": 1e9}',
                                  '{"obs_size": 1099511627776}', '{}', '[4]', '"obs_size"',
                                  'not json', '\udcff', '[' * 100000])
def test_bad_meta_reads_as_absent_with_a_warning(tmp_path, text):
    store = program_cache.ProgramStore(tmp_path, {"what": "meta"})
    fields = {"obs_size": (1, 1 << 20)}
    assert store.meta(fields) is None  # absent: quietly
    store.save_meta({"obs_size": 4, "other": "ignored"})
    assert store.meta(fields) == {"obs_size": 4}
    (store.path / "meta.json").write_text(text, errors="surrogateescape")
    with pytest.warns(UserWarning, match="meta.json unusable"):
        assert store.meta(fields) is None


@pytest.mark.slow
def test_bad_meta_is_rebuilt_by_the_next_start(tmp_path, populated, reference):
    store_dir, entry = copy_of(populated, tmp_path)
    meta = entry / "meta.json"
    good = json.loads(meta.read_text())
    size = good["obs_size"]
    for text, match in [(json.dumps({"obs_size": str(size)}), "unusable"),
                        (json.dumps({"obs_size": -size}), "unusable"),
                        (json.dumps([size]), "unusable"),
                        (json.dumps({"obs_size": size + 3}), "disagrees")]:  # well-formed, wrong
        meta.write_text(text)
        with pytest.warns(UserWarning, match=match):
            progs = train.compile_programs(tiny(), store_dir=store_dir)
        assert not progs.stored and progs.components.learner.obs_size == size
        assert json.loads(meta.read_text()) == good
    assert_same(outcome(progs), reference)


@pytest.mark.slow
def test_programs_that_do_not_compile_here_are_traced_again(tmp_path, populated, reference,
                                                            monkeypatch):
    store_dir, _ = copy_of(populated, tmp_path)
    deserialize = program_cache.export.deserialize
    monkeypatch.setattr(program_cache.export, "deserialize", lambda blob: dataclasses.replace(
        deserialize(blob), platforms=("elsewhere",)))  # sound entries, for another machine
    with pytest.warns(UserWarning, match="failed to (compile|lower)") as record:
        progs = train.compile_programs(tiny(), store_dir=store_dir)
        got = outcome(progs)
    assert any("evaluate.jaxexport failed to lower" in m for m in store_warnings(record))
    assert not progs.stored
    assert_same(got, reference)
    monkeypatch.undo()
    assert_same(start_cleanly(store_dir), reference)


def node(type_name, data, children):
    return {"type": type_name, "data": data, "children": children}


@pytest.mark.parametrize("doc, leaves", [
    (node("os:system", None, []), 0),                                 # not a trusted package
    (node("inspect:ArgInfo", None, [None] * 4), 4),                   # a namedtuple, untrusted
    (node("posix:system", None, [None, None]), 2),
    (node("builtins:eval", None, [None, None]), 2),                   # not a class
    (node("dadac_jax.nowhere:X", None, [None, None]), 2),             # not imported
    (node("builtins:object", None, [None, None]), 2),                 # not a pytree node
    (node("builtins:dict", ["a"], [None, None]), 2),                  # keys and children disagree
    (node("builtins:dict", ["a", "a"], [None, None]), 2),
    (node("builtins:NoneType", None, [None, None]), 2),
    (node("envs.delay:DelayState", {"tuple": []}, [None, None]), 2),  # a dataclass, wrong arity
    (node("builtins:tuple", {"tuple": [1]}, [None, None]), 2),        # does not round-trip
    (node("builtins:tuple", None, [None]), 2),                        # too few leaves
    (node("builtins:tuple", None, [None, None, None]), 2),            # too many
    (node("builtins:tuple", {"wrapped": ["os:system", 1]}, [None, None]), 2),
    (node("builtins:tuple", {"ndarray": ["object", [1], [1]]}, [None, None]), 2),
    (node("builtins:tuple", {"ndarray": ["int8", "ab", {}]}, [None, None]), 2),
    (node("builtins:tuple", {"scalar": ["int8", 1000]}, [None, None]), 2),
    (node("collections:defaultdict", {"tuple": ["os.system", {"tuple": ["a", "b"]}]},
          [None, None]), 2),
    ({"type": "builtins:tuple", "children": [None, None]}, 2),
])
def test_hostile_structures_are_refused(doc, leaves):
    avals = [jax.ShapeDtypeStruct((2,), jnp.float32)] * leaves
    with pytest.raises(ValueError):
        program_cache.decode_tree(json.loads(json.dumps(doc)), avals)
    ok, _ = program_cache.decode_tree(node("builtins:tuple", None, [None] * leaves), avals)
    assert ok == jax.tree.structure(tuple(range(leaves)))


def mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


def test_cache_directories_are_private(tmp_path, monkeypatch):
    store = program_cache.ProgramStore(tmp_path / "a" / "programs", {"what": "double"})
    store.function("double", lambda x: 2 * x, lambda: (jax.ShapeDtypeStruct((3,), jnp.float32),))
    for d in (tmp_path / "a", tmp_path / "a" / "programs", store.path):
        assert mode(d) == 0o700, d
    for f in store.path.iterdir():
        assert mode(f) & 0o077 == 0, f
    monkeypatch.delenv("DADAC_JAX_CACHE_DIR", raising=False)
    options = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
               "jax_persistent_cache_min_entry_size_bytes")
    before = {o: getattr(jax.config, o) for o in options}
    try:
        target = compile_cache.enable(tmp_path / "home" / "dadac_jax" / "jax_compile_cache")
        assert mode(target) == 0o700 and mode(target.parent) == 0o700
        assert mode(tmp_path / "home") == 0o700
        opened = tmp_path / "opened"
        opened.mkdir(mode=0o755)
        os.chmod(opened, 0o755)
        assert mode(compile_cache.enable(opened)) == 0o700  # an existing one of ours is tightened
    finally:
        for o, v in before.items():
            jax.config.update(o, v)
