# Lightning Trainer keyword arguments; scale presets and experiments set epochs per stage.
_target_: lightning.pytorch.Trainer
accelerator: auto
devices: 1
precision: 32-true
max_epochs: 1
# A wall-clock budget per training ("DD:HH:MM:SS" or {hours: 20}; null: none): the training stops at the batch it
# runs out in, and the stage is finished. It is part of the stage key: a larger budget trains another stage.
max_time: null
log_every_n_steps: 10
enable_model_summary: true
deterministic: false
