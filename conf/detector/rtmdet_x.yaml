# RTMDet-x: (deepen, widen) = (1.33, 1.25), 94.8M parameters with one class (mmdet's rtmdet_x_8xb32-300e_coco).
defaults: [rtmdet_tiny, _self_]
name: rtmdet_x
net:
  deepen_factor: 1.33
  widen_factor: 1.25
  exp_on_reg: true
published_weights: rtmdet_x_coco
