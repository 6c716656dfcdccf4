# RTMPose-X (two keypoints) at 288x384: the paper's pose model (init from Body-7 weights when available).
defaults: [rtmpose_t, _self_]
name: rtmpose_x
input_size: [288, 384]
net:
  deepen_factor: 1.33
  widen_factor: 1.25
published_weights: rtmpose_x_body7_halpe26_384x288
