# The CPU demo recipe (the group default): YOLO-n at input 320 on the synthetic 960x540 frames, either the
# 320-px SAHI crops (slice 320, overlap 0.2: 8 per frame) or the whole frame downsampled 3x, trained from
# scratch in a few minutes per domain on two cores. A short warm-up and a fast EMA suit the short run.
defaults: [yolo_n, _self_]
name: demo_yolo_n
input_size: 320
epochs: 10
batch_size: 16

module:
  optimizer:
    lr: 4.0e-3
  scheduler:
    warmup_steps: 50
  ema_momentum: 1.0e-2
  ema_gamma: 100

data:
  val_batch_size: 32
  num_workers: 1
