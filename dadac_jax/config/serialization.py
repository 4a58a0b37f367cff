"""A config on disk: ``config.json`` and the checkpoint record, and how a resumed run relates.

``TrainConfig.to_dict`` / :func:`config_from_dict` write and read a run's
``config.json``. Files carry :data:`FORMAT_VERSION` under ``"format"``; a file
without it was written before formats were numbered (format 1), and the
fields it lacks mean their :data:`ADDED_FIELDS` values, the behaviour it was
trained with. A file of format 2 holds every field but those of
:data:`ADDED_AFTER_FORMAT_2`, which it reads as their values there.
:data:`RESUMABLE_FIELDS` and :func:`config_differences` say which fields a
resumed run may change.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from dadac_jax.agent.learner_config import LearnerConfig
from dadac_jax.config.train_config import FORMAT_VERSION, TrainConfig
from dadac_jax.core import delays as delays_lib
from dadac_jax.core.errors import ConfigError

__all__ = ["FORMAT_VERSION", "FORMATS", "check_format", "config_from_dict", "ADDED_FIELDS",
           "ADDED_AFTER_FORMAT_2", "ADDED_AFTER_FORMAT_3",
           "ADDED_AFTER_FORMAT_4", "RESUMABLE_FIELDS", "config_differences"]

#: The formats this version reads.
FORMATS = (1, 2, 3, 4, FORMAT_VERSION)


def check_format(d: dict, what: str = "the saved config") -> int:
    """The format of the saved ``d`` (1 when it has none); a ConfigError names an unknown one."""
    version = d.get("format", 1)
    if version not in FORMATS or isinstance(version, bool):
        raise ConfigError(f"{what} has format {version!r}, which this version of dadac-jax "
                          f"does not read (it reads formats {FORMATS[0]} to {FORMATS[-1]})")
    return version


def _delay_spec(d):
    """Back from ``DelayDistribution.to_dict()``: the name when it resolves
    to the same PMF, else the PMF itself."""
    if d is None or isinstance(d, str):
        return d
    dist = delays_lib.DelayDistribution.from_dict(d)
    try:
        named = delays_lib.get(d.get("name", ""))
        if named == dist:
            return d["name"]
    except (ValueError, TypeError):
        pass
    return tuple(float(x) for x in d["pmf"])


def config_from_dict(d: dict) -> TrainConfig:
    """Inverse of ``TrainConfig.to_dict`` (reads a run's config.json)."""
    d = dict(d)
    version = check_format(d)
    d.pop("format", None)
    learner = dict(d.pop("learner"))
    # written before a field existed: it means the behaviour trained with
    absent = {**(ADDED_FIELDS if version == 1 else {}),
              **(ADDED_AFTER_FORMAT_2 if version <= 2 else {}),
              **(ADDED_AFTER_FORMAT_3 if version <= 3 else {}),
              **(ADDED_AFTER_FORMAT_4 if version <= 4 else {})}
    for key, old in absent.items():
        part, _, name = key.rpartition(".")
        (learner if part == "learner" else d).setdefault(name, old)
    for k, v in list(learner.items()):
        if isinstance(v, list):
            learner[k] = tuple(v)
    capacity = d.pop("replay_capacity_per_env", None)
    if capacity is not None:  # the replay of a saved run cannot be resized: pin it
        d["replay_capacity"] = int(capacity)
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = set(d) - fields
    if unknown:
        raise ValueError(f"config has unknown fields {sorted(unknown)}")
    if version >= 2:  # written whole: a missing field is a damaged file
        missing = sorted((fields - set(d) - {"replay_capacity", "learner"})
                         | {f"learner.{f.name}" for f in dataclasses.fields(LearnerConfig)
                            if f.name not in learner})
        if missing:
            raise ValueError(f"config (format {version}) lacks the fields {missing}")
    d["obs_delay"] = _delay_spec(d.get("obs_delay"))
    d["action_delay"] = _delay_spec(d.get("action_delay"))
    d["assumed_delay"] = _delay_spec(d.get("assumed_delay"))
    d["env_kwargs"] = tuple(sorted((d.get("env_kwargs") or {}).items()))
    return TrainConfig(learner=LearnerConfig(**learner), **d)


#: Config fields a resumed run may change: budgets and host-side schedules.
#: (``replay_size`` and ``replay_capacity`` are compared through the derived
#: ``replay_capacity_per_env``, the size the saved replay actually has.)
RESUMABLE_FIELDS = frozenset({"total_steps", "eval_every", "eval_episodes", "checkpoint_every",
                              "chunk_steps", "replay_size", "replay_capacity", "vectorization"})

#: Format 1's fields added after checkpoints were first written, or whose
#: default changed since, with the value a config without the field means: the
#: behaviour the run was trained with (an older run resumes unchanged).
ADDED_FIELDS = {"learner.matmul_dtype": "float32", "learner.log_std_min": -20.0,
                "learner.log_std_max": 2.0, "learner.target_policy": False,
                "learner.target_policy_tau": None, "warmup_actions": "uniform",
                "learner.discount_mode": "offset", "learner.offset_samples": None,
                "learner.segment_length": 1, "learner.delay_model": "known",
                "learner.max_delay": None, "delay_forgetting": 1.0, "delay_prior": 1.0,
                "obs_delay_switch": None, "assumed_delay": None, "layout": "auto"}

#: Fields added after format 2, with the value a file without them means.
ADDED_AFTER_FORMAT_2 = {"vectorization": "sync"}
#: Fields added after format 3 (packet loss), with the value a file without them means.
ADDED_AFTER_FORMAT_3 = {"obs_loss": 0.0, "action_loss": 0.0, "control_period_ms": None}
#: Fields added after format 4 (sensor groups), with the value a file without them means.
ADDED_AFTER_FORMAT_4 = {"sensor_delays": ()}

def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and k not in ("obs_delay", "action_delay", "assumed_delay"):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(saved: dict, current: dict) -> list[tuple[str, Any, Any]]:
    """``(field, saved value, current value)`` for each field (dotted, e.g.
    ``learner.discount_mode``) in which a run of ``current`` cannot continue
    one of ``saved``: every field but :data:`RESUMABLE_FIELDS`, a field
    missing from either read as its :data:`ADDED_FIELDS` value. A ConfigError
    names a ``saved`` format this version does not read."""
    check_format(saved)
    normal = lambda d: json.loads(json.dumps(d, default=str))  # noqa: E731  (tuples -> lists)
    a, b = _flatten(normal(saved)), _flatten(normal(current))
    absent = normal({**ADDED_FIELDS, **ADDED_AFTER_FORMAT_2, **ADDED_AFTER_FORMAT_3,
                     **ADDED_AFTER_FORMAT_4})
    a, b = {**absent, **a}, {**absent, **b}
    a.pop("format", None), b.pop("format", None)  # each was read (check_format) as what it means
    return [(key, a.get(key, "<missing>"), b.get(key, "<missing>"))
            for key in sorted(set(a) | set(b))
            if key.split(".")[0] not in RESUMABLE_FIELDS
            and a.get(key, "<missing>") != b.get(key, "<missing>")]
