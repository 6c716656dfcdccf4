# @package task
# Localize one split: boxes by `tiling`, keypoints by the pose model, ray casting -> a predictions file.
# Checkpoints: given paths, or (null) the experiment's stage cache (trained on first use, reused after).
name: localize
fn: synloc_exp.tasks.localize.run
split: ${split}
detector_checkpoint: null
pose_checkpoint: null
predictions: ${paths.output_dir}/predictions_${.split}.json
overwrite: false
