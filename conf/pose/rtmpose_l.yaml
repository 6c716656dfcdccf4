# RTMPose-l (two keypoints, 192x256): rtmpose_t's recipe with CSPNeXt-l.
defaults: [rtmpose_t, _self_]
name: rtmpose_l
net:
  deepen_factor: 1.0
  widen_factor: 1.0
