"""The config fields a command line offers: :func:`cli_options`."""

from __future__ import annotations

from dadac_jax.agent.learner_config import LearnerConfig
from dadac_jax.config.train_config import TrainConfig
from dadac_jax.core.config_fields import CliOption, options_of

__all__ = ["CliOption", "cli_options"]


def cli_options() -> list[CliOption]:
    """Every field of :class:`TrainConfig` and its :class:`LearnerConfig`
    that a flag sets, in field order: a new field is a new flag."""
    return options_of(TrainConfig) + options_of(LearnerConfig, "learner.")
