# RTMDet-tiny (mmdet's rtmdet_tiny_8xb32-300e_coco: CSPNeXt backbone, CSPNeXtPAFPN neck, RTMDetSepBNHead) at
# (deepen, widen) = (0.167, 0.375), 4.87M parameters with one class. This file holds the paper's recipe
# (fine-tuning 20 epochs at input 1280, batch 16, AdamW with warm-up and cosine, EMA of the weights, flip /
# scale / colour augmentations); the other sizes inherit it and change the network only, and `default` (the CPU
# demo) shortens it.
name: rtmdet_tiny
train_domain: sahi_crops   # sahi_crops: the fixed SAHI-grid windows of each frame (grid.*); full: whole frames
input_size: 1280           # letterbox side, a multiple of 32
epochs: 20
batch_size: 16
monitor: val/AP
monitor_mode: max
# A local mmdet RTMDet COCO checkpoint (.pth) of this size to start from, its person row as the one class;
# nothing is downloaded.
init_checkpoint: null

net:
  _target_: synloc_exp.models.rtmdet.RTMDet
  deepen_factor: 0.167
  widen_factor: 0.375
  num_classes: 1
  neck_channels: null      # null: int(256 * widen_factor), as in every RTMDet size
  num_csp_blocks: null     # CSP blocks per neck layer; null: max(round(3 * deepen_factor), 1), as in every size
  feat_channels: null      # head tower width; null: neck_channels
  stacked_convs: 2
  exp_on_reg: false        # distances regressed raw (RTMDet-tiny, s) or through exp (m, l, x)
  backbone_weights: null   # a local CSPNeXt checkpoint (mmdet keys, `backbone.` prefix ok); never downloaded

module:
  _target_: synloc_exp.training.detector.module.DetectorModule
  optimizer:
    _target_: torch.optim.AdamW
    _partial_: true
    lr: 2.0e-3
    weight_decay: 0.05       # not applied to norms and biases
  scheduler:
    _target_: synloc_exp.training.optim.warmup_cosine
    _partial_: true
    warmup_steps: 500
    min_lr_ratio: 0.05
  loss:
    _target_: synloc_exp.training.detector.loss.DetectionLoss
    assigner:
      _target_: synloc_exp.training.detector.assigner.TaskAlignedAssigner
      topk: 10
      alpha: 0.5
      beta: 6.0
      center_radius: 2.5     # strides; lets people smaller than a stride-8 cell get positives
    cls_loss: quality_focal  # quality_focal | varifocal
    box_loss: giou           # giou | ciou | diou
    cls_weight: 1.0
    box_weight: 2.0
  # Decoding for validation / test AP (COCO practice): low score floor, up to 300 boxes.
  score_threshold: 0.001
  nms_iou_threshold: 0.65
  max_detections: 300
  ema_momentum: 2.0e-4       # null disables the EMA
  ema_gamma: 2000

data:
  _target_: synloc_exp.training.detector.data.DetectorDataModule
  train_domain: ${..train_domain}
  input_size: ${..input_size}
  train_split: train
  val_split: val
  test_split: test
  batch_size: ${..batch_size}
  val_batch_size: 16
  num_workers: 4
  min_visible_fraction: 0.25 # a person cut by a crop edge is kept (clipped) when >= 25 % of its box is inside
  min_size: 2.0
  jpeg_quality: 95
  flip_prob: 0.5
  scale_range: [0.75, 1.25]
  hsv_gains: [0.015, 0.5, 0.3]
  mosaic_prob: 0.0

# Used by the localization pipeline only (changing it retrains nothing).
inference:
  nms_iou_threshold: 0.65
  max_detections: 300

trainer:                     # merged over the top-level `trainer` node for this stage
  max_epochs: ${..epochs}
  num_sanity_val_steps: 0
  check_val_every_n_epoch: 1
