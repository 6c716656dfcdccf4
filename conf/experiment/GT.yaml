# @package _global_
# GT: ground-truth boxes with score 1 and A1's pose model: the upper bound of any detector.
defaults:
  - override /task: experiment
  - override /tiling: gt
task:
  experiment: GT
  description: "Upper bound: ground-truth boxes with A1's pose model, position from the pose keypoint."
tags:
  experiment: GT
