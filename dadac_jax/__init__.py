"""dadac-jax: Delay-Aware Distributional Actor-Critic in JAX.

The public API (each name is imported on first use, so ``import dadac_jax``
stays cheap):

* training: :class:`TrainConfig`, :class:`LearnerConfig`, :mod:`presets`,
  :func:`make_learner` and :func:`train`;
* using a trained run: :func:`load_policy`, :class:`Policy`, :func:`load_run`;
* delays: :mod:`delays` (distributions by name, PMFs, convolution).

The layers, each a subpackage importing only those before it: :mod:`~dadac_jax.core`
(leaves), :mod:`~dadac_jax.agent` (the algorithm), :mod:`~dadac_jax.config`,
:mod:`~dadac_jax.runfiles` (a run on disk), :mod:`~dadac_jax.training`, and
:mod:`~dadac_jax.policy` (loading a trained run).
"""

from __future__ import annotations

import importlib

__all__ = ["delays", "presets", "TrainConfig", "LearnerConfig", "make_learner", "train",
           "load_policy", "load_run", "Policy"]
__version__ = "0.1.0"

_WHERE = {"delays": ("dadac_jax.core.delays", None), "presets": ("dadac_jax.config.presets", None),
          "TrainConfig": ("dadac_jax.config.train_config", "TrainConfig"),
          "LearnerConfig": ("dadac_jax.agent.learner_config", "LearnerConfig"),
          "make_learner": ("dadac_jax.agent.learner", "make_learner"),
          "train": ("dadac_jax.training.trainer", "train"),
          "load_policy": ("dadac_jax.policy", "load_policy"),
          "load_run": ("dadac_jax.policy", "load_run"), "Policy": ("dadac_jax.policy", "Policy")}


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module 'dadac_jax' has no attribute {name!r}")
    module, attr = _WHERE[name]
    value = importlib.import_module(module)
    if attr is not None:
        value = getattr(value, attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
