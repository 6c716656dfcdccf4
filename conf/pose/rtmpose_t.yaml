# RTMPose-t with the head contracted to two keypoints (pelvis, pelvis_ground), mmpose's 192x256 input.
# The recipe is the paper's (AdamW 1e-4, cosine to 5e-6) with mmpose's options (warm-up, no decay on norms
# and biases, EMA, gradient clipping). The other sizes inherit this file and change the network only.
name: rtmpose_t
input_size: [192, 256]   # (w, h), multiples of 32
sigma: null              # SimCC label sigma (x, y) in bins; null: mmpose's value for the input size
init_checkpoint: null    # a local mmpose RTMPose checkpoint (.pth) to start from; nothing is downloaded
published_weights: null  # the published weights `scale=paper` starts from (a name in orchestration/weights.py)
init_input_size: null    # that checkpoint's input (w, h) when it differs from input_size
num_threads: null        # torch intra-op threads while training, testing and localizing; null: torch's default
monitor: val/world_err_median
monitor_mode: min
early_stopping:            # stop after `patience` validation rounds without `monitor` improving; null: off
  patience: null           # the cosine keeps its horizon (trainer.max_epochs) either way
inference:                 # how keypoints are read from the SimCC logits, at validation and in the pipeline
  decode: argmax           # RTMPose's best bin; `expectation`: the mean bin under softmax(decode_beta * logits)
  decode_beta: ${..module.loss_beta}
  # In the pipeline (validation keeps mmpose's flip): the mirrored crop's x logits mapped back exactly; `mmpose`:
  # the bins reversed, as mmpose's flip test, which decodes half an input pixel to the right at split 2.
  flip_mode: exact

net:
  _target_: synloc_exp.models.rtmpose.RTMPose
  deepen_factor: 0.167
  widen_factor: 0.375
  num_keypoints: 2
  input_size: ${..input_size}
  simcc_split_ratio: 2.0
  hidden_dims: 256
  s: 128
  expansion_factor: 2.0
  feature_stride: 32       # the backbone map the head reads (RTMPose: 32, the last stage)

module:
  _target_: synloc_exp.training.pose.module.PoseModule
  optimizer:
    _target_: torch.optim.AdamW
    _partial_: true
    lr: 1.0e-4
    weight_decay: 0.05
  scheduler:
    _target_: synloc_exp.training.optim.warmup_cosine
    _partial_: true
    warmup_steps: 1000
    warmup_start_factor: 1.0e-3
    min_lr: 5.0e-6
    cosine_start: 0.0        # 0: cosine over the whole run (paper); 0.5: mmpose's second-half cosine
  sigma: ${..sigma}
  loss_beta: 10.0
  label_softmax: true
  no_decay_norm_bias: true
  ema_momentum: 2.0e-4       # null disables the EMA
  ema_gamma: 2000
  flip_test: true
  flip_indices: [0, 1]
  decode: ${..inference.decode}
  decode_beta: ${..inference.decode_beta}

data:
  _target_: synloc_exp.training.pose.data.PoseDataModule
  train_split: train
  val_split: val
  test_split: test
  input_size: ${..input_size}
  padding: 1.25
  margin: 1.6              # the cache keeps 1.6x the padded box around each person for the augmentations
  density: 1.0
  jpeg_quality: 95
  batch_size: 128
  val_batch_size: 128
  num_workers: 2
  augment:
    flip_prob: 0.5
    shift_factor: 0.16
    shift_prob: 0.3
    scale_range: [0.5, 1.5]
    rotate_factor: 90.0
    rotate_prob: 0.6
    color_prob: 1.0
    brightness_delta: 32.0
    contrast_range: [0.5, 1.5]
    saturation_range: [0.5, 1.5]
    hue_delta: 18.0
    blur_prob: 0.1
    dropout_prob: 1.0
    dropout_size: [0.2, 0.4]

trainer:                   # merged over the top-level `trainer` node for this stage
  max_epochs: 700
  gradient_clip_val: 35.0
  check_val_every_n_epoch: 5   # the paper picks its best of 700 epochs on val; every epoch would cost 10-20 %
