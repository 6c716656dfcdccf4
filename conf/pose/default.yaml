# The CPU demo recipe (the group default): RTMPose-t at 64x96 on the synthetic 960x540 frames, trained from
# scratch in about 10 minutes on one core of the 2-core demo machine (the data loader takes the other).
# The demo's people are 10-30 px tall, so a 64x96 crop already upsamples them; at such inputs the
# stride-32 map leaves the head 6 numbers per keypoint and it learns no localization in minutes (measured:
# 1.2-1.3 px errors, the box-relative mean), so the head reads the stride-16 map (24 per keypoint).
defaults: [rtmpose_t, _self_]
name: demo_rtmpose_t
input_size: [64, 96]
num_threads: 1

net:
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
  max_epochs: 16
  check_val_every_n_epoch: 4
