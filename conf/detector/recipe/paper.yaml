# The paper's detector recipe, shared by every network of the group (rtmdet_tiny.yaml and yolo26_l.yaml add the
# network and its loss): fine-tuning 20 epochs at input 1280, batch 16, AdamW with warm-up and cosine, EMA of
# the weights, flip / scale / colour augmentations. `default` (the CPU demo) shortens it.
train_domain: sahi_crops   # sahi_crops: the fixed SAHI-grid windows of each frame (grid.*); full: whole frames
input_size: 1280           # letterbox side, a multiple of 32
epochs: 20
batch_size: 16
num_threads: null          # torch intra-op threads while training, testing and detecting; null: torch's default
monitor: val/AP
monitor_mode: max
early_stopping:            # stop after `patience` validation rounds without `monitor` improving; null: off
  patience: null
init_checkpoint: null      # a local checkpoint of the network to start from (the network's file says which kind)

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
  jpeg_quality: 95           # of the cached samples (pixels: cache)
  pixels: cache              # cache: samples cut once into JPEGs; frames: cut from the decoded frames by the loaders
  flip_prob: 0.5
  scale_range: [0.75, 1.25]
  hsv_gains: [0.015, 0.5, 0.3]
  mosaic_prob: 0.0
  # Whole frames only (train_domain: full), needs pixels: frames: with probability zoom_prob a frame is seen at a
  # zoom drawn in zoom_range times its fit-to-input scale (1: the whole frame; frame side / input side: native
  # pixels, as the SAHI tiles of the B2 / A2 arms show people), as a random input-sized view.
  zoom_prob: 0.0
  zoom_range: [1.0, 1.0]

# Used by the localization pipeline only (changing it retrains nothing).
inference:
  nms_iou_threshold: 0.65
  max_detections: 300

trainer:                     # merged over the top-level `trainer` node for this stage
  max_epochs: ${..epochs}
  num_sanity_val_steps: 0
  check_val_every_n_epoch: 1
