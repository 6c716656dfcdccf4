"""Training: the Lightning modules and data modules of the detector (``training.detector``) and the pose
model (``training.pose``), and what both share: schedules and parameter groups, the EMA, seeding and the
Trainer plumbing (atomic checkpoints, resume).

Knows nothing about Hydra. May import :mod:`synloc_exp.models`, :mod:`synloc_exp.evaluation`,
:mod:`synloc_exp.data` and the algorithms; never inference, orchestration or tasks.
"""
