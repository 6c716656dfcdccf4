# @package _global_
# A2: the detector trained on whole frames, run on BAAT windows.
defaults:
  - override /task: experiment
  - override /tiling: baat
task:
  experiment: A2
  description: "Whole-frame detector on BAAT windows, position from the pose keypoint."
detector:
  train_domain: full
tags:
  experiment: A2
