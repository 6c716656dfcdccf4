# YOLO-s: (deepen, widen) = (0.33, 0.5), 9.3M parameters.
defaults: [yolo_n, _self_]
name: yolo_s
net:
  deepen_factor: 0.33
  widen_factor: 0.5
