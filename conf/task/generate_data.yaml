# @package task
# Generate (or reuse) the synthetic benchmark of the `data` settings and log its statistics per split. With
# `data.release` (conf/data/synthetic.yaml) it is written as the release publishes it, and the task prints
# the `data=synloc data.root=<root>` that runs on it as released data.
name: generate_data
fn: synloc_exp.tasks.generate_data.run
splits: ${data.splits}
overwrite: false  # regenerate the splits even when they are complete
montage_frames: 4  # frames per split drawn with their ground truth into montage_<split>.png (0: none)
