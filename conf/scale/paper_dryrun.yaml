# @package _global_
# The paper's settings on a few frames, on the CPU: `make paper-dryrun` runs the seven-arm ablation at this scale
# in at most 20 minutes on two cores and prints each stage's memory, disk and seconds per step, crop and frame.
# Kept from `paper`: RTMDet-m at input 1280 on 1280 / 0.2 SAHI crops (or whole frames), BAAT (delta 5, coarse
# pass at 0.001 with every coarse box steering, max_iter 100), RTMPose-X at 288x384 with the flip test, and
# every other recipe value but those set below.
defaults:
  - paper
  - override /data: synthetic
  - override /trainer: cpu
  - _self_
scale_name: paper_dryrun
# Synthetic frames of the release's size, people drawn at that size (no supersampling), two per split.
data:
  width: 3840
  height: 2160
  supersample: 1
  num_images:
    train: 2
    val: 2
    test: 2
    challenge: 2
# A few optimizer steps per training: one epoch of at most 2 batches and one validation batch, for both models
# (each model's `trainer` values are merged over this node).
trainer:
  limit_train_batches: 2
  limit_val_batches: 1
# From scratch (nothing is downloaded here), with small training batches. Loader workers 0 and small inference
# batches keep the 2-core, 24 GB machine under about 12 GB; neither is in a stage key.
detector:
  init_checkpoint: null
  epochs: 1
  batch_size: 2
  data:
    val_batch_size: 4
    num_workers: 0
pose:
  init_checkpoint: null
  data:
    batch_size: 8
    val_batch_size: 16
    num_workers: 0
  trainer:
    max_epochs: 1
    check_val_every_n_epoch: 1  # the recipe's every 5 would never validate in one epoch
pipeline:
  device: cpu
  autocast: false
  num_workers: 0
  frames_per_batch: 1
  detector_batch_size: 4
  pose_batch_size: 16
task:
  qualitative_frames: 1  # the MLflow figures of one 4K frame per arm
