# @package _global_
# C: the detector trained on whole frames, run on the whole frame letterboxed to its input.
defaults:
  - override /task: experiment
  - override /tiling: full
task:
  experiment: C
  description: "Whole-frame detector on the whole frame (letterboxed), position from the pose keypoint."
detector:
  train_domain: full
tags:
  experiment: C
