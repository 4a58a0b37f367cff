"""Leaves: what every layer above shares, importing nothing else of the project.

* :mod:`~dadac_jax.core.delays`: delay distributions by name, PMFs, convolution;
* :mod:`~dadac_jax.core.types`: the transition and batch pytrees;
* :mod:`~dadac_jax.core.errors`: the errors a run reports, and option placeholders in messages;
* :mod:`~dadac_jax.core.validation`: checks of integers and numbers that name the bad value;
* :mod:`~dadac_jax.core.env_info`: the env ``info`` fields the learner and trainer read;
* :mod:`~dadac_jax.core.config_fields`: config fields that carry their command-line help;
* :mod:`~dadac_jax.core.processes`: which process this is among a run's processes.
"""
