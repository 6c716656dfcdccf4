# Lightning Trainer keyword arguments; scale presets and experiments set epochs per stage.
_target_: lightning.pytorch.Trainer
accelerator: auto
devices: 1
precision: 32-true
max_epochs: 1
log_every_n_steps: 10
enable_model_summary: true
deterministic: false
