# Primary config: only the defaults list and a few top-level values. Experiments are appended with
# `+experiment=NAME` (there is deliberately no `experiment` slot here), scale presets with `scale=`.
defaults:
  - paths: default
  - data: synthetic
  - trainer: default
  - logger: mlflow
  - hydra: default
  - detector: default
  - pose: default
  - tiling: full
  - pipeline: default
  - task: inspect_data
  - claims: paper
  # After _self_, so that a scale preset overrides the values below; experiments come last of all.
  - _self_
  - scale: demo

seed: 0
# The SAHI grid shared by SAHI-crop detector training and the sahi/baat tilings (set per scale).
grid:
  slice_size: 320
  overlap: 0.2
split: val
tags: {}
# The paired bootstrap behind the claims' verdicts (an ablation's summary, task=evaluate with task.arms): the
# frames of `split` resampled with replacement, the same resample for every arm, from their predictions files.
bootstrap:
  enabled: true
  split: test
  resamples: 1000
  seed: 0
  level: 0.95

hydra:
  # The project root joins the search path (absolute, from the package location), so `+sweeps=NAME` finds
  # sweeps/NAME.yaml from any working directory.
  searchpath:
    - file://${synloc_root:}
