"""Network building blocks shared by the detector and the pose model (plain PyTorch, no Hydra)."""

from synloc_exp.models.cspnext import PRESETS as CSPNEXT_PRESETS
from synloc_exp.models.cspnext import CSPNeXt

__all__ = ["CSPNEXT_PRESETS", "CSPNeXt"]
