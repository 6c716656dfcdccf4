"""The paper's second stage: a two-keypoint RTMPose trained top-down on person crops.

- :mod:`synloc_exp.pose.data`: crop geometry, the on-disk crop cache, augmentation, datasets and the data module;
- :mod:`synloc_exp.pose.module`: ``PoseModule`` (training recipe, EMA, validation metrics);
- :mod:`synloc_exp.pose.metrics`: pixel errors, world error of the ray-cast ground point, mAP-LocSim;
- :mod:`synloc_exp.pose.inference`: ``estimate(model, frames, boxes)`` and ``load_pose_net(checkpoint)``;
- :mod:`synloc_exp.pose.train`: the ``train_pose(cfg, out_dir, tracker)`` stage and ``evaluate_pose``.
"""
