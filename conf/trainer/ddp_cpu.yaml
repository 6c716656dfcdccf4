# DDP over CPU processes (gloo): the multi-process path on a machine without GPUs, e.g. 2 ranks on 2 cores.
# Lightning re-launches the script once per extra rank. torch's SyncBatchNorm runs on GPUs only, so every
# rank normalizes with its own batch's statistics (README, "Scale-out").
defaults: [ddp]
accelerator: cpu
devices: 2
precision: 32-true
sync_batchnorm: false
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: gloo
