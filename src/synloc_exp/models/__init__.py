"""Network building blocks shared by the detector and the pose model (plain PyTorch, no Hydra)."""

from synloc_exp.models.cspnext import PRESETS as CSPNEXT_PRESETS
from synloc_exp.models.cspnext import CSPNeXt
from synloc_exp.models.rtmcc import RTMCCBlock, RTMCCHead, ScaleNorm
from synloc_exp.models.rtmpose import RTMPose
from synloc_exp.models.simcc import KLDiscretLoss, SimCCCodec, flip_average, simcc_sigma

__all__ = [
    "CSPNEXT_PRESETS",
    "CSPNeXt",
    "KLDiscretLoss",
    "RTMCCBlock",
    "RTMCCHead",
    "RTMPose",
    "ScaleNorm",
    "SimCCCodec",
    "flip_average",
    "simcc_sigma",
]
