# @package _global_
# The paper's settings on the released data (3840x2160 frames): YOLO-L-class detector fine-tuned 20 epochs
# at input 1280 on 1280x1280 SAHI crops (or whole frames), BAAT from a 1280 / 0.2 grid, RTMPose-X at
# 288x384 for 700 epochs with batch 128, on GPUs. Point data.root at the download (see the README).
defaults:
  - override /data: synloc
  - override /detector: yolo_l
  - override /pose: rtmpose_x
  - override /trainer: gpu
scale_name: paper
grid:
  slice_size: 1280
  overlap: 0.2
pipeline:
  device: cuda
  num_workers: 6
  frames_per_batch: 4
  detector_batch_size: 16
  pose_batch_size: 256
