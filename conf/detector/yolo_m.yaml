# YOLO-m: (deepen, widen) = (0.5, 0.625), 17.5M parameters.
defaults: [yolo_n, _self_]
name: yolo_m
net:
  deepen_factor: 0.5
  widen_factor: 0.625
