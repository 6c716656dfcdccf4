# RTMPose-s (two keypoints, 192x256): rtmpose_t's recipe with CSPNeXt-s.
defaults: [rtmpose_t, _self_]
name: rtmpose_s
net:
  deepen_factor: 0.33
  widen_factor: 0.5
