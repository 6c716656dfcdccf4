# @package _global_
# The CPU demo (the default): 960x540 synthetic frames (a 4x downsample of the release), slice 320 / overlap
# 0.2 (8 windows like the paper's 4K grid), detector input 320 (the paper's 3x full-frame downsample), the
# group defaults' demo recipes (YOLO-n, RTMPose-t at 64x96): the whole ablation in under 45 minutes.
scale_name: demo
