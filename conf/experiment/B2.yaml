# @package _global_
# B2: the detector trained on whole frames, run on the fixed SAHI grid.
defaults:
  - override /task: experiment
  - override /tiling: sahi
task:
  experiment: B2
detector:
  train_domain: full
tags:
  experiment: B2
