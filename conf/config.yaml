# Primary config: only the defaults list and a few top-level values. Experiments are appended with
# `+experiment=NAME` (there is deliberately no `experiment` slot here), scale presets with `scale=`.
defaults:
  - paths: default
  - data: synthetic
  - trainer: default
  - logger: mlflow
  - hydra: default
  - task: inspect_data
  - scale: demo
  - _self_

seed: 0
split: val
tags: {}
