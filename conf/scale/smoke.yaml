# @package _global_
# Seconds-long runs for tests: a handful of 480x270 frames, the smallest models at tiny inputs, one epoch.
scale_name: smoke
data:
  width: 480
  height: 270
  num_images:
    train: 6
    val: 4
    test: 4
    challenge: 2
grid:
  slice_size: 160
  overlap: 0.2
detector:
  input_size: 160
  epochs: 1
  batch_size: 8
  module:
    scheduler:
      warmup_steps: 2
  data:
    val_batch_size: 8
    num_workers: 0
pose:
  input_size: [64, 96]
  module:
    scheduler:
      warmup_steps: 2
  data:
    batch_size: 16
    val_batch_size: 32
    num_workers: 0
  trainer:
    max_epochs: 1
pipeline:
  num_workers: 0
task:
  qualitative_frames: 1
