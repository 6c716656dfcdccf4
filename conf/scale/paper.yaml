# @package _global_
# The paper's settings on the released data (3840x2160 frames): RTMDet-m fine-tuned from its COCO weights for
# 20 epochs at input 1280 on 1280x1280 SAHI crops (or whole frames), BAAT from a 1280 / 0.2 grid, RTMPose-X at
# 288x384 from its Body-7 weights for 700 epochs with batch 128, on GPUs. Point data.root at the download and
# fetch the two weight files first (`python -m synloc_exp task=fetch_weights scale=paper`; see the README).
defaults:
  - override /data: synloc
  - override /detector: rtmdet_m
  - override /pose: rtmpose_x
  - override /trainer: gpu
scale_name: paper
grid:
  slice_size: 1280
  overlap: 0.2
# Each model starts from the published weights its config names (`published_weights`; null: from scratch):
# RTMDet-m's COCO file here, yolo26l.pt with detector=yolo26_l, RTMPose-X's Body-7 file.
detector:
  init_checkpoint: ${synloc_weights:${paths.weights_dir},${detector.published_weights}}
pose:
  init_checkpoint: ${synloc_weights:${paths.weights_dir},${pose.published_weights}}
  init_input_size: [288, 384]  # the Body-7 weights' input (w, h)
pipeline:
  device: cuda
  num_workers: 6
  frames_per_batch: 4
  detector_batch_size: 16
  pose_batch_size: 256
