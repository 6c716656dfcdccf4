# The paper's findings (docs/results.md section 6), one comparison each, judged by the paired bootstrap of
# `bootstrap.split` (conf/config.yaml). A claim reads "value(a) - value(b) is <direction> than `than`" (0 by
# default) for two arms on one `metric`, or for one arm on two `metrics`; `paper` holds the published figures.
# Metric names and units are metrics.json's without the split: LocSim as a fraction (0.9744 = 97.44).
# Add a claim for an arm of your own in a file with `defaults: [paper]` (claims=mine) or on the command line.
a1_above_b1_box_ap:
  finding: A1 above B1 on AP
  metric: box_AP
  arms: [A1, B1]
  direction: greater
  paper: {A1: 0.9128, B1: 0.7895}
a1_above_b1_box_ap_l:
  finding: A1 above B1 on AP_L
  metric: box_AP_L
  arms: [A1, B1]
  direction: greater
  paper: {A1: 0.9728, B1: 0.1808}
a1_above_b1_box_ar_l:
  finding: A1 above B1 on AR_L
  metric: box_AR_L
  arms: [A1, B1]
  direction: greater
  paper: {A1: 0.9955, B1: 0.4232}
b1_ap_l_below_b2:
  finding: B1's AP_L far below B2's
  metric: box_AP_L
  arms: [B2, B1]
  direction: greater
  paper: {B2: 0.9743, B1: 0.1808}
b1_ap_l_below_a1:
  finding: B1's AP_L far below A1's
  metric: box_AP_L
  arms: [A1, B1]
  direction: greater
  paper: {A1: 0.9728, B1: 0.1808}
c_below_b2_on_small:
  finding: C weakest on small athletes (below B2)
  metric: box_AP_S
  arms: [B2, C]
  direction: greater
  paper: {B2: 0.8220, C: 0.7668}
c_below_a2_on_small:
  finding: C weakest on small athletes (below A2)
  metric: box_AP_S
  arms: [A2, C]
  direction: greater
  paper: {A2: 0.8496, C: 0.7668}
a2_above_b2_on_small:
  finding: A2 above B2 on AP_S
  metric: box_AP_S
  arms: [A2, B2]
  direction: greater
  paper: {A2: 0.8496, B2: 0.8220}
gt_above_a1:
  finding: GT boxes above A1 on mAP-LocSim
  metric: map_locsim
  arms: [GT, A1]
  direction: greater
  paper: {GT: 0.9886, A1: 0.9744}
gt_within_5_points_of_a1:
  finding: GT boxes only slightly above A1 (within 5 points)
  metric: map_locsim
  arms: [GT, A1]
  direction: less
  than: 0.05
  paper: {GT: 0.9886, A1: 0.9744}
a1_above_bbox_bottom:
  finding: two-keypoint pose far above the box bottom
  metric: map_locsim
  arms: [A1, bbox_bottom]
  direction: greater
  paper: {A1: 0.9744}
a1_near_field_above_curve:
  finding: near-field error larger than the far-field one (A1)
  metrics: [gc_near_field_mae_px, gc_curve_mae_px]
  arms: [A1]
  direction: greater
  paper: {gc_near_field_mae_px: 24.830, gc_curve_mae_px: 0.333}
