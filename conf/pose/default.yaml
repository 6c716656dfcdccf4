# The CPU demo recipe (the group default): RTMPose-t at 64x96 on the synthetic 960x540 frames, trained from
# scratch in about 10 minutes on one core of the 2-core demo machine (the data loader takes the other).
# Measured idle, an epoch takes 33 s on one thread and 23 s on two, but the thread count changes the float
# arithmetic and so the trained model: this recipe's model (seed 0, one thread) reaches test mAP-LocSim
# 0.805 with ground-truth boxes; with seed=1 it gave 0.762, on two threads 0.792, on two threads for 24
# epochs 0.782, at 96x128 for 12 epochs 0.771 (val: 0.762, 0.718, 0.733, 0.749, 0.750). The 0.8 target
# sits at the top of that spread.
# The demo's people are 10-30 px tall, so a 64x96 crop already upsamples them; at such inputs the
# stride-32 map leaves the head 6 numbers per keypoint and it learns no localization in minutes (measured:
# 1.2-1.3 px errors, the box-relative mean), so the head reads the stride-16 map (24 per keypoint).
defaults: [rtmpose_t, _self_]
name: demo_rtmpose_t
input_size: [64, 96]
num_threads: 1
# The keypoint is the mean bin of the trained distribution rather than its best bin (RTMPose, paper scale):
# at these small inputs a bin is half an input pixel, and on val with ground-truth boxes the mean gave
# mAP-LocSim 0.762 against 0.749 for the argmax (world error median 0.133 m against 0.140 m).
inference:
  decode: expectation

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
