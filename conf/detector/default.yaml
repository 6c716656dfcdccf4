# The CPU demo recipe (the group default): a small RTMDet at input 320 on the synthetic 960x540 frames, either the
# 320-px SAHI crops (slice 320, overlap 0.2: 8 per frame) or the whole frame downsampled 3x, trained from
# scratch on two cores. A short warm-up and a fast EMA suit the short run.
defaults: [rtmdet_tiny, _self_]
name: demo_rtmdet
input_size: 320
# Epochs per training domain. A frame gives 8 SAHI crops, each as costly as a whole letterboxed frame, so the
# crop detector gets fewer epochs: 5 (750 steps of 16) against 20 full-frame ones (380 steps). Both were one
# sixth longer (6 and 24) until the CPU kernels were pinned to AVX2 (issue 26), which slows an AVX-512 machine's
# steps; with them the ablation took over its 45 minutes on AVX2-only CPUs. Stage times, the pin's cost and AP50
# per crop epoch: docs/results.md sections 10 and 11.
epochs_by_domain:
  full: 20
  sahi_crops: 5
epochs: ${.epochs_by_domain.${.train_domain}}
batch_size: 16
# Two intra-op threads while training and detecting, on any machine: the thread count changes the float
# arithmetic (ATen's parallel reductions), so with it fixed a machine with more cores trains the same model.
num_threads: 2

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
  # Samples cut from the decoded frames (no JPEG cache), so that the whole frames can be zoomed: half of the
  # full-frame detector's samples see the frame at 1x to 3x its fit-to-input scale (3: the 960x540 frames' native
  # pixels at input 320, what the 320-px tiles of B2 and A2 show it), as the paper's COCO-trained detector saw
  # people at many scales (issue 26). The crop detector is not zoomed.
  pixels: frames
  zoom_prob: 0.5
  zoom_range: [1.0, 3.0]
