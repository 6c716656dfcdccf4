"""Training: the Lightning modules and data modules of the detector (``training.detector``) and the pose
model (``training.pose``), and what both share: schedules and parameter groups, the EMA, the training sampler
and loader whose randomness a resumed run replays (``training.sampling``), seeding and the Trainer plumbing
(atomic checkpoints, exact resume).

Knows nothing about Hydra. May import :mod:`synloc_exp.models`, :mod:`synloc_exp.evaluation`,
:mod:`synloc_exp.data` and the algorithms; never inference, orchestration or tasks.
"""
