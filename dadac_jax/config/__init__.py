"""Configuration: what to train, with which learner, and how runs relate.

* :class:`LearnerConfig` (the learner: algorithm, networks, hyperparameters)
  and :class:`TrainConfig` (env, delays, budget, schedules, seeds; it holds a
  ``LearnerConfig``). Both are frozen dataclasses, validated when made;
  shape fields are static, the traced hyperparameters are derived from the
  fields named by :class:`Hyperparams`.
* The named configurations (``paper``, ``official``, ``fast``): :data:`PRESETS`,
  :func:`make`.
* How saved configs relate to this version: ``TrainConfig.to_dict`` /
  :func:`config_from_dict` (a run's ``config.json``), :data:`ADDED_FIELDS`
  (what a config saved before a field existed means), :data:`RESUMABLE_FIELDS`
  and :func:`config_differences` (which fields a resumed run may change).

Modules: :mod:`~dadac_jax.config.train_config` (:class:`TrainConfig`; the
learner's own config is :mod:`dadac_jax.agent.learner_config`),
:mod:`~dadac_jax.config.presets`, :mod:`~dadac_jax.config.serialization`,
:mod:`~dadac_jax.config.cli`.
"""

from dadac_jax.agent.learner_config import DELAY_MODELS, Hyperparams, LearnerConfig
from dadac_jax.config.cli import CliOption, cli_options
from dadac_jax.config.presets import PRESETS, algos, make
from dadac_jax.config.serialization import (ADDED_FIELDS, FORMAT_VERSION, RESUMABLE_FIELDS,
                                            check_format, config_differences, config_from_dict)
from dadac_jax.config.train_config import (INT32_MAX, LAYOUTS, WARMUP_ACTIONS, Delays,
                                           TrainConfig, parse_delay_switch)

__all__ = [
    "LearnerConfig", "Hyperparams", "TrainConfig", "Delays", "WARMUP_ACTIONS", "DELAY_MODELS",
    "LAYOUTS", "INT32_MAX", "parse_delay_switch",
    "PRESETS", "make", "algos", "config_from_dict", "FORMAT_VERSION", "check_format",
    "ADDED_FIELDS", "RESUMABLE_FIELDS", "config_differences", "CliOption", "cli_options",
]
