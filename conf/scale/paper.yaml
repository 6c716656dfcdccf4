# @package _global_
# The paper's settings on the released data (3840x2160 frames).
defaults:
  - override /data: synloc
scale_name: paper
