# The CPU demo recipe (the group default): RTMPose-t at 96x128 on the synthetic 960x540 frames, trained
# from scratch in a few minutes on two cores. Smaller augmentations and a faster EMA suit the short run.
defaults: [rtmpose_t, _self_]
name: demo_rtmpose_t
input_size: [96, 128]

module:
  optimizer:
    lr: 2.0e-3
  scheduler:
    warmup_steps: 50
  ema_momentum: 2.0e-3
  ema_gamma: 200

data:
  batch_size: 32
  val_batch_size: 128
  num_workers: 0
  augment:
    scale_range: [0.75, 1.25]
    rotate_factor: 20.0
    rotate_prob: 0.3
    color_prob: 0.5
    dropout_prob: 0.3

trainer:
  max_epochs: 8
