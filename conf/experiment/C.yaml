# @package _global_
# C: the detector trained on whole frames, run on the whole frame letterboxed to its input.
defaults:
  - override /task: experiment
  - override /tiling: full
task:
  experiment: C
detector:
  train_domain: full
tags:
  experiment: C
