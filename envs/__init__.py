"""Delayed environments: ``dadac_envs.make(name, obs_delay=..., action_delay=...)``.

* :mod:`dadac_envs.registry`: the names, their sizes and ``make`` (the
  compiled path: Brax MJX tasks, MuJoCo Playground, the pure-JAX envs),
  each wrapped in the jittable delay transform :mod:`dadac_envs.delay`;
* :mod:`dadac_envs.gymnasium_delay`: the same delays for a Gymnasium env, on the
  host, in plain numpy (it imports neither JAX nor Brax).

The registry's names are re-exported here and imported on first use, so
``import dadac_envs.gymnasium_delay`` stays free of JAX (a Gymnasium worker
process imports only what it steps).
"""

from __future__ import annotations

import importlib

__all__ = ["make", "make_simulator", "names", "canonical_name", "describe", "EnvInfo",
           "DelayWrapper", "DelayState", "Pendulum", "PointReach", "canonicalize",
           "STEP_INFO_KEYS", "BRAX_ENVS", "BRAX_SIZES", "DEFAULT_EPISODE_LENGTH"]

_SUBMODULES = ("registry", "delay", "delay_info", "delay_queues", "canonical", "pendulum", "point",
               "playground", "gymnasium_delay", "sensor_queues")


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name not in __all__:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.registry"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__) | set(_SUBMODULES))
