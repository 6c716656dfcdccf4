# @package _global_
# The CPU demo (the default): 960x540 synthetic frames (a 4x downsample of the release), slice 320 / overlap
# 0.2 (8 windows like the paper's 4K grid), detector input 320 (the paper's 3x full-frame downsample), the
# group defaults' demo recipes (a small RTMDet, RTMPose-t at 64x96): the whole ablation in under 45 minutes on two
# cores (figures and the machines they were measured on: docs/results.md section 11).
scale_name: demo
tiling:
  # Which coarse boxes steer BAAT's growth (the paper: every box of its 0.001 pass). The demo's small
  # detectors return many large low-score boxes at 0.001; with all of them steering, the windows grow far
  # beyond the grid and are downscaled into the detector. From 0.25 only confident boxes steer and BAAT
  # still grows the windows; `+sweeps=baat_tuning` explores it (measured values: docs/results.md).
  steer_threshold: 0.25
