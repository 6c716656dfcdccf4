# @package task
# Raw scenes (objects.json, camera_matrix.npy, lens.json, rgb.jpg) -> a split of the released layout.
name: convert_scenes
fn: synloc_exp.tasks.convert_scenes.run
source: null
out: ${paths.data_dir}/converted
split: val
overwrite: false
