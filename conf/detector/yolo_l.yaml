# YOLO-l: (deepen, widen) = (0.67, 0.75), 25.6M parameters. The paper's detector class (YOLO26-L, ~25M).
defaults: [yolo_n, _self_]
name: yolo_l
net:
  deepen_factor: 0.67
  widen_factor: 0.75
