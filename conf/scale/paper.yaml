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
detector:
  init_checkpoint: ${paths.weights_dir}/rtmdet_m_8xb32-300e_coco_20220719_112220-229f527c.pth
pose:
  init_checkpoint: ${paths.weights_dir}/rtmpose-x_simcc-body7_pt-body7-halpe26_700e-384x288-7fb6e239_20230606.pth
  init_input_size: [288, 384]  # the Body-7 weights' input (w, h)
pipeline:
  device: cuda
  num_workers: 6
  frames_per_batch: 4
  detector_batch_size: 16
  pose_batch_size: 256
