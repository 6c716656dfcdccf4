# Detection-time tiling (the paper's section 3.1). `full`: the whole frame letterboxed to the detector input.
# The other strategies inherit every key from here and change `strategy`; the window keys are unused by `full`.
strategy: full
slice_size: ${grid.slice_size}
overlap: ${grid.overlap}
# sahi: also detect on the whole frame (SAHI's perform_standard_pred); baat: merge the coarse pass too.
full_frame_pass: true
# BAAT's coarse pass runs at this deliberately low confidence (the paper: 0.001).
coarse_score: 0.001
# Coarse boxes at or above this score steer the expansion; null: every coarse box (the paper).
steer_threshold: null
delta: 5
max_iter: 100
# Merging across windows: nms | greedynmm | none, metric iou | ios. NMS/IOU 0.5 is what SAHI itself runs at
# a confidence below 0.1 (it switches silently; here the choice is explicit). The results keep low-score
# boxes (score_threshold 0.05: the threshold is chosen later on val), and GREEDYNMM/IOS would fold every
# low-score box that contains a true one into its union, losing the true boxes (see docs/results.md).
# SAHI's GREEDYNMM/IOS 0.5 default suits thresholds of 0.1 and above (a warning says so otherwise).
merge_method: nms
merge_metric: iou
merge_threshold: 0.5
# Detections kept per frame (the score threshold of the results is chosen on val by mAP-LocSim's best F1).
score_threshold: 0.05
max_detections: 100
