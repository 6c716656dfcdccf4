# @package _global_
# A1 (the paper's method): the detector trained on SAHI crops, run on BAAT windows.
defaults:
  - override /task: experiment
  - override /tiling: baat
task:
  experiment: A1
  description: "The paper's method: SAHI-crop detector on BAAT windows, position from the pose keypoint."
detector:
  train_domain: sahi_crops
tags:
  experiment: A1
