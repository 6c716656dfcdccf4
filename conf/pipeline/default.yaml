# The localizer around the tiling: where positions come from, how boxes are scored, batching.
# keypoint: ray-cast the pose model's pelvis_ground; bbox_bottom: the box bottom centre (no pose model).
position: keypoint
# detection: the detector's score; detection_x_keypoint: times the ground keypoint's probability (its best SimCC bin's).
score_mode: detection
frames_per_batch: 4
num_workers: 1
# Both networks under torch.autocast (bfloat16 where the GPU has it, else float16) on a CUDA device; a CPU runs
# float32 whatever this says. It changes the results, so it is in the localize key.
autocast: false
detector_batch_size: 16
pose_batch_size: 64
device: cpu
