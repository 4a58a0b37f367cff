"""The named configurations: ``paper``, ``official``, ``fast``.

They live in :mod:`dadac_jax.config` with the configs themselves (its
docstring says what each sets); this module is their short name:
``presets.make("fast", env="pendulum")``.
"""

from dadac_jax.config import PRESETS, algos, config_from_dict, make

__all__ = ["PRESETS", "make", "algos", "config_from_dict"]
