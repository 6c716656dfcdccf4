# @package _global_
# The ablation matrix under several seeds: python -m synloc_exp +sweeps=seeds [scale=smoke] [seed=0,1,2,3]
# [+experiment=A1,GT] (a sweep on the command line replaces the file's; Hydra refuses hydra.sweeper.params.seed=0,1).
# Every seed trains its own detectors and pose model (the seed is in every training stage's key) and the
# summary reports each arm's mean and spread over the seeds, and each claim's verdict per seed. At the demo
# scale one seed is one `make ablations` (seed 0's stages are reused from a finished one), so it is documented,
# not run by default; its time and figures: docs/results.md section 11.
hydra:
  mode: MULTIRUN
  sweep:
    dir: ${paths.outputs_dir}/seeds/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${task.experiment}_seed${seed}
  sweeper:
    params:
      seed: 0,1,2
      +experiment: C,B1,B2,A1,A2,GT,bbox_bottom
  callbacks:
    sweep:
      _target_: synloc_exp.orchestration.sweep.SweepTracking
      name: seeds
      tracking_uri: ${logger.tracking_uri}
      experiment_name: ${logger.experiment_name}
      summary_dir: ${paths.outputs_dir}/seeds
      enabled: ${logger.enabled}
