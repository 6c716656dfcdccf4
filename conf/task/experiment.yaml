# @package task
# One experiment end to end (selected by +experiment=NAME, which also picks this task).
name: experiment
fn: synloc_exp.tasks.experiment.run
experiment: null
# The arm in one line: the MLflow run's description (each conf/experiment/ file sets its own).
description: null
# Localized and evaluated; the score threshold is chosen on `threshold_split` (best F1 at tau 1) and
# applied unchanged to the others, as on the evaluation server.
splits: [val, test, challenge]
threshold_split: val
consistency_splits: [test]
# Submission zips (results.json + metadata.json) for these splits.
submit_splits: [test, challenge]
qualitative_frames: 2
# Box AP_S/M/L use COCO's area ranges scaled by (width / this)^2, so small/medium/large keep the paper's 4K
# meaning on smaller frames (at 960 px every athlete is COCO-small otherwise); null: COCO's absolute ranges.
box_area_reference_width: 3840
