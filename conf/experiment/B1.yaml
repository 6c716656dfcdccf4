# @package _global_
# B1: the detector trained on SAHI crops, run on the fixed SAHI grid.
defaults:
  - override /task: experiment
  - override /tiling: sahi
task:
  experiment: B1
detector:
  train_domain: sahi_crops
tags:
  experiment: B1
