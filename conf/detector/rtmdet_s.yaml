# RTMDet-s: (deepen, widen) = (0.33, 0.5), 8.86M parameters with one class (mmdet's rtmdet_s_8xb32-300e_coco).
defaults: [rtmdet_tiny, _self_]
name: rtmdet_s
net:
  deepen_factor: 0.33
  widen_factor: 0.5
published_weights: rtmdet_s_coco
