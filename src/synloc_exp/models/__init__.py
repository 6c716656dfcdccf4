"""Networks, plain PyTorch (no Hydra, no Lightning): the CSPNeXt backbone, the RTMPose head (RTMCC, SimCC
codec and loss), the detector networks (RTMDet; YOLO26, ultralytics' own, from the optional `[yolo26]` extra,
imported only when one is built), the loaders of mmpose, mmdet and ultralytics checkpoints and the safe
checkpoint reader they use.

May import :mod:`synloc_exp.io` only (and, for YOLO26, ultralytics).
"""

from synloc_exp.models.checkpoint_io import StateDictMismatch, check_state_dict
from synloc_exp.models.convert_mmpose import load_mmpose_weights
from synloc_exp.models.cspnext import PRESETS as CSPNEXT_PRESETS
from synloc_exp.models.cspnext import CSPNeXt
from synloc_exp.models.rtmcc import RTMCCBlock, RTMCCHead, ScaleNorm
from synloc_exp.models.rtmdet import RTMDet, load_mmdet_weights
from synloc_exp.models.rtmpose import RTMPose
from synloc_exp.models.simcc import KLDiscretLoss, SimCCCodec, flip_average, simcc_sigma
from synloc_exp.models.yolo26 import YOLO26, load_ultralytics_weights

__all__ = [
    "CSPNEXT_PRESETS",
    "CSPNeXt",
    "KLDiscretLoss",
    "RTMCCBlock",
    "RTMCCHead",
    "RTMDet",
    "RTMPose",
    "ScaleNorm",
    "SimCCCodec",
    "StateDictMismatch",
    "YOLO26",
    "check_state_dict",
    "flip_average",
    "load_mmdet_weights",
    "load_mmpose_weights",
    "load_ultralytics_weights",
    "simcc_sigma",
]
