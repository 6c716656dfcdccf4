# @package _global_
# A hyperparameter sweep on A1: BAAT's margin delta x the score above which coarse boxes steer expansion.
# python -m synloc_exp +sweeps=baat_tuning [scale=smoke]; the detector and pose stages are shared.
hydra:
  mode: MULTIRUN
  sweep:
    dir: ${paths.outputs_dir}/baat_tuning/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${task.experiment}
  sweeper:
    params:
      +experiment: A1
      tiling.delta: 2,5,10
      tiling.steer_threshold: null,0.05,0.25
  callbacks:
    sweep:
      _target_: synloc_exp.orchestration.sweep.SweepTracking
      name: baat_tuning
      tracking_uri: ${logger.tracking_uri}
      experiment_name: ${logger.experiment_name}
      summary_dir: ${paths.outputs_dir}/baat_tuning
      enabled: ${logger.enabled}
