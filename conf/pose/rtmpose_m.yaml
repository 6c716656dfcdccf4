# RTMPose-m (two keypoints, 192x256): rtmpose_t's recipe with CSPNeXt-m.
defaults: [rtmpose_t, _self_]
name: rtmpose_m
net:
  deepen_factor: 0.67
  widen_factor: 0.75
