# SLURM through hydra-submitit-launcher (an optional extra: `pip install -e '.[slurm]'`). Each experiment of a
# sweep becomes one job; with a shared cache they build each stage once and wait for each other's locks:
#   MLFLOW_TRACKING_URI=http://<mlflow server>:5000 python -m synloc_exp +sweeps=ablations scale=paper \
#       hydra/launcher=slurm paths.cache_dir=/shared/synloc/cache paths.data_dir=/shared/synloc/data
# Multi-GPU jobs: add trainer=ddp and raise tasks_per_node / gpus_per_node together (one task per GPU).
defaults:
  - submitit_slurm
timeout_min: 2880
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
cpus_per_task: 8
mem_gb: 64
partition: null
account: null
name: synloc-${hydra.job.name}
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
