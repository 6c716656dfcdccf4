run:
  dir: ${paths.outputs_dir}/runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${task.name}
sweep:
  dir: ${paths.outputs_dir}/multiruns/${now:%Y-%m-%d}/${now:%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
