# @package _global_
# The paper's ablation matrix: `make ablations` (= python -m synloc_exp +sweeps=ablations scale=demo).
# Each experiment is one job; shared stages (dataset, detectors, pose model) are built once and reused.
hydra:
  mode: MULTIRUN
  sweep:
    dir: ${paths.outputs_dir}/ablations/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${task.experiment}
  sweeper:
    params:
      +experiment: C,B1,B2,A1,A2,GT,bbox_bottom
  callbacks:
    sweep:
      _target_: synloc_exp.orchestration.sweep.SweepTracking
      name: ablations
      tracking_uri: ${logger.tracking_uri}
      experiment_name: ${logger.experiment_name}
      summary_dir: ${paths.outputs_dir}/ablations
      enabled: ${logger.enabled}
