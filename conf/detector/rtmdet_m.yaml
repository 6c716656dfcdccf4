# RTMDet-m: (deepen, widen) = (0.67, 0.75), 24.7M parameters (24.66M with one class; mmdet's
# rtmdet_m_8xb32-300e_coco). The paper's detector class: YOLO26-L has 24.8M (fused).
defaults: [rtmdet_tiny, _self_]
name: rtmdet_m
net:
  deepen_factor: 0.67
  widen_factor: 0.75
  exp_on_reg: true
published_weights: rtmdet_m_coco
