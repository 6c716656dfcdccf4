# @package _global_
# A1 (the paper's method): the detector trained on SAHI crops, run on BAAT windows.
defaults:
  - override /task: experiment
  - override /tiling: baat
task:
  experiment: A1
detector:
  train_domain: sahi_crops
tags:
  experiment: A1
