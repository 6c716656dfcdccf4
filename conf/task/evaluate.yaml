# @package task
# Score a predictions file as the SynLoc server does: mAP-LocSim, precision, recall, F1 and frame accuracy at
# tau 1 and 5, at the score threshold chosen on val (val_metrics) or given, else the best-F1 one at tau 1
# (reused for every tau); plus box AP, the bbox surrogate and the geometric consistency when the
# predictions allow them, and optionally the Codabench zip.
name: evaluate
fn: synloc_exp.tasks.evaluate.run
split: ${split}
gt: null                            # annotation file; null: the configured data's <split> annotations
predictions: null                   # results json (required)
val_predictions: null               # the val predictions: the threshold is chosen there (best F1 at tau 1) and val is scored too
threshold_split: val
val_metrics: null                   # metrics.json of an experiment or a val evaluation (or a submission's metadata.json)
score_threshold: null               # overrides val_metrics
position_from_keypoint_index: null  # null: position_on_pitch; 1: ray-cast the pelvis_ground keypoint
taus: [1.0, 5.0]
boxes: auto                         # auto: when every prediction has a bbox
bbox_surrogate: auto                # auto: when every prediction has a bbox
geometric_consistency: auto         # auto: when the predictions have two keypoints and the GT keypoints_3d
consistency_bin_width: 1.0          # metres
near_field: [7.0, 12.0]             # metres
box_area_reference_width: 3840      # box AP_S/M/L ranges scaled by (width / this)^2, as in the experiment; null: COCO's
submission: null                    # path of a Codabench zip to write (results.json + metadata.json)
# Several arms at once, instead of task.predictions: a sweep folder (outputs/ablations/<date>), or a map of arm
# names to experiments' output folders, task.arms='{A1: runs/a1, B1: runs/b1}'. The claims (claims=) are judged
# on a paired bootstrap (bootstrap.*) of bootstrap.split from each folder's predictions_<split>.json at its
# val-chosen threshold, against task.gt or the annotation file each arm was scored on; writes claims.json/.md.
arms: null
