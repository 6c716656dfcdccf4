"""Reading published checkpoints (mmpose's, mmdet's) safely: torch's ``weights_only`` loader with an allowlist
for the numpy arrays mmengine writes into the metadata, and nothing else unless the caller trusts the file.
"""

from __future__ import annotations

import importlib
import os
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

# What mmengine's Runner pickles besides tensors: numpy arrays and scalars in ``meta`` (``dataset_meta``). These
# rebuild plain arrays and nothing else, so the safe loader may allow them; any other global needs trusted=True.
NUMPY_GLOBALS = (
    "numpy.core.multiarray._reconstruct",
    "numpy._core.multiarray._reconstruct",
    "numpy.core.multiarray.scalar",
    "numpy._core.multiarray.scalar",
    "numpy.ndarray",
    "numpy.dtype",
)


def _numpy_global(name: str):
    allowed = name in NUMPY_GLOBALS or (name.startswith("numpy.dtypes.") and name.endswith("DType"))
    if not allowed:
        return None
    module, _, attr = name.rpartition(".")
    with warnings.catch_warnings():  # numpy 2 warns on the numpy.core alias that numpy 1 checkpoints name
        warnings.simplefilter("ignore", DeprecationWarning)
        return getattr(importlib.import_module(module), attr), name


def safe_load(path: Path) -> Mapping:
    """A checkpoint through torch's safe loader (``weights_only``), allowing the numpy arrays mmengine writes into
    its metadata; a checkpoint needing any other global is refused, naming it."""
    names = torch.serialization.get_unsafe_globals_in_checkpoint(path)
    allowed = [_numpy_global(name) for name in names]
    refused = [name for name, entry in zip(names, allowed, strict=True) if entry is None]
    if refused:
        raise ValueError(
            f"{path}: the safe loader refuses the globals {refused} (only tensors and numpy arrays are allowed); "
            "if you trust the file, pass trusted=True"
        )
    # The dtype classes the arrays are rebuilt with (numpy >= 1.25) are not listed among the file's globals.
    dtypes = [getattr(np.dtypes, name) for name in dir(np.dtypes) if name.endswith("DType")]
    with torch.serialization.safe_globals([*allowed, *dtypes]):
        return torch.load(path, map_location="cpu", weights_only=True)


def read_checkpoint(path: str | os.PathLike, trusted: bool = False) -> Mapping:
    """The checkpoint at ``path``: through :func:`safe_load`, or fully unpickled when ``trusted`` (only for a
    file you trust)."""
    path = Path(path)
    if trusted:
        return torch.load(path, map_location="cpu", weights_only=False)
    return safe_load(path)


def extract_state_dict(checkpoint: Mapping) -> Mapping[str, torch.Tensor]:
    """The weights of an mmengine checkpoint (``{"state_dict": ...}``) or of a bare state dict."""
    state = checkpoint.get("state_dict", checkpoint)
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError("checkpoint: expected a dict of tensors, or a dict with a 'state_dict' of tensors")
    return state
