# YOLO-x: (deepen, widen) = (1.0, 1.0), 53.9M parameters.
defaults: [yolo_n, _self_]
name: yolo_x
net:
  deepen_factor: 1.0
  widen_factor: 1.0
