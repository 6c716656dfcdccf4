"""Inference: batched detection (``detector``), batched top-down pose estimation (``pose``) and the
``Localizer`` that tiles a frame (full, SAHI grid, BAAT or ground-truth boxes), detects, estimates the two
keypoints and ray-casts the ground point (``localizer``).

May import :mod:`synloc_exp.models`, :mod:`synloc_exp.data` and the algorithms (geometry, tiling, boxes);
never training, orchestration or tasks.
"""
