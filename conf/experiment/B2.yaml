# @package _global_
# B2: the detector trained on whole frames, run on the fixed SAHI grid.
defaults:
  - override /task: experiment
  - override /tiling: sahi
task:
  experiment: B2
  description: "Whole-frame detector on the fixed SAHI grid plus the full frame, position from the pose keypoint."
detector:
  train_domain: full
tags:
  experiment: B2
