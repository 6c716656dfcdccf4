# @package _global_
# B1: the detector trained on SAHI crops, run on the fixed SAHI grid.
defaults:
  - override /task: experiment
  - override /tiling: sahi
task:
  experiment: B1
  description: "SAHI-crop detector on the fixed SAHI grid plus the full frame, position from the pose keypoint."
detector:
  train_domain: sahi_crops
tags:
  experiment: B1
