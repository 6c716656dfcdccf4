# @package _global_
# A2: the detector trained on whole frames, run on BAAT windows.
defaults:
  - override /task: experiment
  - override /tiling: baat
task:
  experiment: A2
detector:
  train_domain: full
tags:
  experiment: A2
