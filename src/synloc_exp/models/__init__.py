"""Networks, plain PyTorch (no Hydra, no Lightning): the CSPNeXt backbone, the RTMPose head (RTMCC, SimCC
codec and loss), the detector network, and the loader of mmpose checkpoints.

May import :mod:`synloc_exp.io` only.
"""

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
