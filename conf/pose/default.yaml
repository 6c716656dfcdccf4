# The CPU demo recipe (the group default): RTMPose-t at 64x96 on the synthetic 960x540 frames, trained from
# scratch in 14-17 minutes on one core of the 2-core demo machine (the data loader takes the other; an
# epoch takes 33-42 s). One thread keeps the arithmetic, and so the trained model, the same from run to
# run: a clean clone reproduces the numbers to the last digit, and a different thread count trains a
# different model.
# Test mAP-LocSim with ground-truth boxes (val in brackets), seeds 0 / 1: this recipe 0.811 (0.759) / 0.816
# (0.785); with 16 epochs 0.803 (0.741) / 0.798 (0.754); with 16 epochs and mmpose's label width for the
# input size (sigma 1.63, 2.12) 0.805 (0.762) / 0.762 (0.718).
# The demo's people are 10-30 px tall, so a 64x96 crop already upsamples them; at such inputs the
# stride-32 map leaves the head 6 numbers per keypoint and it learns no localization in minutes (measured:
# 1.2-1.3 px errors, the box-relative mean), so the head reads the stride-16 map (24 per keypoint).
defaults: [rtmpose_t, _self_]
name: demo_rtmpose_t
input_size: [64, 96]
# Twice the label width of mmpose's rule, which keeps the label's share of the crop and gives 1.63 and 2.12
# bins (0.8 and 1.1 input pixels) at 64x96: the wider labels cut the spread between seeds from 0.043 to
# 0.005 at 16 epochs (above).
sigma: [3.27, 4.24]
num_threads: 1
# The keypoint is the mean bin of the trained distribution rather than its best bin (RTMPose, paper scale):
# at these small inputs a bin is half an input pixel, and on val with ground-truth boxes the mean gave
# mAP-LocSim 0.762 against 0.749 for the argmax (world error median 0.133 m against 0.140 m; measured on
# the 16-epoch model with mmpose's label width).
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
  max_epochs: 24
  check_val_every_n_epoch: 4
