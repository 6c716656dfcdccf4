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
  data:
    num_workers: ${synloc_workers:}  # from the machine's cores, one left to the main process (in no stage key)
    # Samples cut from the decoded frames by the loader workers: no 200-320 GB crop cache to cut before the first
    # step, and the very pixels inference feeds the network (no JPEG re-encoding).
    pixels: frames
    # Validation every epoch on a fixed 1,000 of the ~9K val frames (8 crops each), evenly strided: the whole
    # split at score 0.001 and 300 boxes is minutes of pycocotools per epoch.
    val_max_frames: 1000
pose:
  init_checkpoint: ${synloc_weights:${paths.weights_dir},${pose.published_weights}}
  init_input_size: [288, 384]  # the Body-7 weights' input (w, h)
  # The cosine keeps its 700-epoch horizon; training stops after 10 validations (50 epochs) without a better
  # val/world_err_median (the paper's best came at epoch 62 of 700).
  early_stopping:
    patience: 10
  data:
    num_workers: ${synloc_workers:}
    # The crop cache (~680K crops of 42.5K 4K frames) cut by a pool of processes: null, one a core up to 8 (the
    # cache is the same for any count, in no key).
    cache_workers: null
pipeline:
  device: cuda
  autocast: true
  num_workers: ${synloc_workers:}
  frames_per_batch: 4
  detector_batch_size: 16
  pose_batch_size: 256
