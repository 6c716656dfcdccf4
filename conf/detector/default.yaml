# The CPU demo recipe (the group default): a small RTMDet at input 320 on the synthetic 960x540 frames, either the
# 320-px SAHI crops (slice 320, overlap 0.2: 8 per frame) or the whole frame downsampled 3x, trained from
# scratch on two cores. A short warm-up and a fast EMA suit the short run.
defaults: [rtmdet_tiny, _self_]
name: demo_rtmdet
input_size: 320
# Epochs per training domain. A frame gives 8 SAHI crops, each as costly as a whole letterboxed frame, so the
# crop detector gets fewer epochs: 6 (900 steps of 16) against 24 full-frame ones (456 steps), to keep the
# demo ablation short. Stage times and AP50 per crop epoch: docs/results.md.
epochs_by_domain:
  full: 24
  sahi_crops: 6
epochs: ${.epochs_by_domain.${.train_domain}}
batch_size: 16

published_weights: null  # no published weights for this size

net:
  # RTMDet-tiny's depth at two thirds of its width (widen 0.25 against 0.375: 2.17M parameters, neck and head
  # 64 wide), as cheap per step on two cores as the demo's earlier detector; no mmdet checkpoint has this size.
  widen_factor: 0.25
  # Trained from scratch, raw distances start about a pixel wide: their IoU-weighted box loss (mmdet's) is then
  # near zero and the regression barely starts in a short run. Through exp every box starts two strides wide,
  # as in RTMDet-m/l/x.
  exp_on_reg: true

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
  # The zoom of whole frames (issue 26) is off until measured; to try it on the full-frame detector:
  # pixels: frames, zoom_prob: 0.5, zoom_range: [1.0, 3.0] (3: the 960x540 frames' native pixels at input 320).
