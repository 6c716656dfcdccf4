# The CPU demo recipe (the group default): RTMPose-t at 64x96 on the synthetic 960x540 frames, trained from
# scratch on the 2-core demo machine. Training times, the results per seed and the variants tried:
# docs/results.md.
defaults: [rtmpose_t, _self_]
name: demo_rtmpose_t
input_size: [64, 96]
# SimCC label sigma (x, y) in bins: twice mmpose's rule for the input size (that rule keeps the label's share
# of the crop and gives 1.63 and 2.12 bins, 0.8 and 1.1 input pixels, at 64x96). The wider labels make
# training runs of different seeds land close together.
sigma: [3.27, 4.24]
# Two intra-op threads while training and localizing, on any machine (the count changes the float arithmetic, so
# a fixed one trains the same model wherever it runs). Two are faster than one on the idle 2-core machine and far
# slower when another heavy job shares those cores (docs/results.md sections 2 and 11).
num_threads: 2
# The keypoint is the mean bin of the trained distribution rather than its best bin (RTMPose, paper scale):
# at these small inputs a bin is half an input pixel.
inference:
  decode: expectation

net:
  # The demo's people are 10-30 px tall, so a 64x96 crop already upsamples them; at such inputs the stride-32
  # map leaves the head 6 numbers per keypoint, too few to learn localization in minutes, so the head reads
  # the stride-16 map (24 per keypoint).
  feature_stride: 16

module:
  optimizer:
    lr: 2.0e-3
  scheduler:
    warmup_steps: 50
  ema_momentum: 2.0e-3
  ema_gamma: 200

data:
  batch_size: 64
  val_batch_size: 128
  num_workers: 1
  augment:
    scale_range: [0.85, 1.15]
    rotate_factor: 10.0
    rotate_prob: 0.3
    color_prob: 0.5
    dropout_prob: 0.2

trainer:
  max_epochs: 20  # 24 until the CPU kernels were pinned (issue 26; see conf/detector/default.yaml)
  check_val_every_n_epoch: 4
