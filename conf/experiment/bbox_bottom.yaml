# @package _global_
# bbox_bottom: A1's detections, position from the box bottom centre (no pose model): the surrogate baseline.
defaults:
  - override /task: experiment
  - override /tiling: baat
task:
  experiment: bbox_bottom
  description: "Surrogate baseline: A1's detections, position from the box bottom centre (no pose model)."
detector:
  train_domain: sahi_crops
pipeline:
  position: bbox_bottom
tags:
  experiment: bbox_bottom
