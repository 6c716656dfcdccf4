# @package _global_
# The CPU demo (the default): 960x540 synthetic frames (a 4x downsample of the release), slice 320 / overlap
# 0.2 (8 windows like the paper's 4K grid), detector input 320 (the paper's 3x full-frame downsample), the
# group defaults' demo recipes (YOLO-n, RTMPose-t at 64x96): the whole ablation in about 50 minutes (README).
scale_name: demo
tiling:
  # Which coarse boxes steer BAAT's growth (the paper: every box of its 0.001 pass). The demo's small
  # detectors return many large low-score boxes at 0.001, and with all of them steering the windows grow
  # to 3.5x the grid's area and are downscaled 2-3x into the detector (measured on val, crop detector:
  # box AP50 0.11 with every box steering, 0.60 at 0.1, 0.64 at 0.25, 0.66 at 0.5; full-frame detector
  # 0.58, 0.67, 0.62). 0.25 keeps BAAT growing (1.5 iterations per frame); `+sweeps=baat_tuning` explores it.
  steer_threshold: 0.25
