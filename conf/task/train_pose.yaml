# @package task
# Train the two-keypoint pose model on ground-truth crops (config group `pose`), then evaluate it with
# ground-truth boxes on `evaluate_splits` (pixel errors, world error of the ground point, mAP-LocSim).
name: train_pose
fn: synloc_exp.tasks.train_pose.run
out_dir: null            # null: the run's output folder; training resumes from <out_dir>/checkpoints/last.ckpt
evaluate_splits: [test]
