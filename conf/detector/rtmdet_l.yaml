# RTMDet-l: (deepen, widen) = (1.0, 1.0), 52.3M parameters with one class (mmdet's rtmdet_l_8xb32-300e_coco).
defaults: [rtmdet_tiny, _self_]
name: rtmdet_l
net:
  deepen_factor: 1.0
  widen_factor: 1.0
  exp_on_reg: true
published_weights: rtmdet_l_coco
