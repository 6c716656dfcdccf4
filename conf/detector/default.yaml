# The CPU demo recipe (the group default): YOLO-n at input 320 on the synthetic 960x540 frames, either the
# 320-px SAHI crops (slice 320, overlap 0.2: 8 per frame) or the whole frame downsampled 3x, trained from
# scratch in a few minutes per domain on two cores. A short warm-up and a fast EMA suit the short run.
defaults: [yolo_n, _self_]
name: demo_yolo_n
input_size: 320
# A frame gives 8 SAHI crops, each as costly as a whole letterboxed frame: 6 crop epochs (900 steps of 16)
# and 24 full-frame epochs (456 steps) take 15.8 and 7.8 minutes on the 2-core demo machine (measured idle
# in a clean-clone `make ablations`; 17.8 and 8.7 minutes on a slower day). Test-crop AP50 of the crop
# detector (measured): 0.781 after 4 epochs, 0.798 after 5, 0.807 after 6.
epochs_by_domain:
  full: 24
  sahi_crops: 6
epochs: ${.epochs_by_domain.${.train_domain}}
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
