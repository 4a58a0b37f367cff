"""Training: the compiled programs and the host loop that runs them.

* :mod:`~dadac_jax.training.programs`: the env, replay and learner assembled into one
  compiled chunk;
* :mod:`~dadac_jax.training.evaluation`: deterministic episodes of the delayed env;
* :mod:`~dadac_jax.training.layout`: the device mesh and how a run splits over it;
* :mod:`~dadac_jax.training.memory`: what a run's arrays need, checked before allocating;
* :mod:`~dadac_jax.training.compiling`, :mod:`~dadac_jax.training.compile_cache`,
  :mod:`~dadac_jax.training.program_cache`: compilation and the stores of compiled programs;
* :mod:`~dadac_jax.training.distributed`: several processes under JAX's runtime;
* :mod:`~dadac_jax.training.trainer`: ``train(config, run_dir)``, the host loop.
"""
