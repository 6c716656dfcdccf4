"""Orchestration: the project's paths and config resolvers, the stage cache and every stage key, the
experiment and its stages, sweeps, MLflow tracking and the task runner.

The only layer that reads Hydra configs into library objects; it may import every layer below it
(reporting, inference, training, evaluation, models, data and the algorithms), never :mod:`synloc_exp.tasks`.
"""
