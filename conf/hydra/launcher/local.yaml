# submitit_local: every job of a sweep is a fresh subprocess that unpickles its config and inherits this
# process' environment, as a SLURM job does (hydra/launcher=slurm), but on this machine. submitit's local
# executor starts every job it is handed at once: the sweeper's batch size sets how many run side by side.
#   python -m synloc_exp +sweeps=ablations scale=smoke hydra/launcher=local hydra.sweeper.max_batch_size=1
defaults:
  - submitit_local
timeout_min: 60
cpus_per_task: 2   # recorded only: the local executor does not pin CPUs
tasks_per_node: 1
nodes: 1
name: synloc-${hydra.job.name}
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
