# Multi-GPU on one node. Lightning re-launches the script per rank and passes hydra.run.dir to them.
defaults: [default]
accelerator: gpu
devices: -1
strategy: ddp
sync_batchnorm: true
precision: ${synloc_precision:}  # as trainer=gpu
