"""The two-keypoint RTMPose's training: ``PoseModule`` (SimCC labels, KL loss, EMA, flip test), the crop
cache and augmentation (``data``) and its validation metrics (``metrics``)."""
