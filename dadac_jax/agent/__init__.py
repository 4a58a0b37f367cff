"""The algorithm: pure functions over pytrees, no file I/O, no environment.

* :mod:`~dadac_jax.agent.networks`: the actor and the twin critics;
* :mod:`~dadac_jax.agent.replay`: the replay of delayed transitions, sampled as windows;
* :mod:`~dadac_jax.agent.targets`: offset weights and the value-corrected targets;
* :mod:`~dadac_jax.agent.estimators`: the target's estimators (exact, sampled offsets, segments);
* :mod:`~dadac_jax.agent.losses`: the DSAC-T and expected-value critic losses;
* :mod:`~dadac_jax.agent.baselines`: State Augmentation-MLP's and BPQL's critic views;
* :mod:`~dadac_jax.agent.algorithms`: the algorithm table, one row per ``algo``;
* :mod:`~dadac_jax.agent.delay_estimation`: the delay PMF measured from the packets' delays;
* :mod:`~dadac_jax.agent.learner_config`: :class:`LearnerConfig` and its traced hyperparameters;
* :mod:`~dadac_jax.agent.learner_state`: the learner's state and its ``Learner`` interface;
* :mod:`~dadac_jax.agent.updates`: the critic and policy halves of one update;
* :mod:`~dadac_jax.agent.learner`: ``make_learner``, which assembles them.
"""
