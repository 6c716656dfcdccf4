"""Reading published checkpoints (mmpose's, mmdet's) safely: torch's ``weights_only`` loader with an allowlist
for the numpy arrays mmengine writes into the metadata, and nothing else unless the caller trusts the file; and
the one check that a converted state dict fits a model, naming every key that does not.
"""

from __future__ import annotations

import importlib
import os
import pickle
import re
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
# How torch's weights_only unpickler names the global it refuses.
_REFUSED_GLOBAL = re.compile(r"Unsupported global: GLOBAL (\S+)")
# Keys named in a mismatch message, per kind; the exception carries them all.
SHOWN_KEYS = 10


def _numpy_global(name: str):
    allowed = name in NUMPY_GLOBALS or (name.startswith("numpy.dtypes.") and name.endswith("DType"))
    if not allowed:
        return None
    module, _, attr = name.rpartition(".")
    with warnings.catch_warnings():  # numpy 2 warns on the numpy.core alias that numpy 1 checkpoints name
        warnings.simplefilter("ignore", DeprecationWarning)
        return getattr(importlib.import_module(module), attr), name


def _refused(path: Path, names: list[str]) -> ValueError:
    return ValueError(
        f"{path}: the safe loader refuses the globals {names} (only tensors and numpy arrays are allowed); "
        "if you trust the file, pass trusted=True"
    )


def safe_load(path: Path) -> Mapping:
    """A checkpoint through torch's safe loader (``weights_only``), allowing the numpy arrays mmengine writes into
    its metadata; a checkpoint needing any other global is refused, naming it.

    Both of torch's formats load: the zip format (``torch.save``'s default, mmengine's ``save_checkpoint``) and
    the legacy one that mmpose's ``publish_model`` writes (``_use_new_zipfile_serialization=False``), whose
    globals cannot be listed before unpickling, so the first refused one is named.
    """
    path = Path(path)
    # The dtype classes the arrays are rebuilt with (numpy >= 1.25) are not listed among the file's globals.
    dtypes = [getattr(np.dtypes, name) for name in dir(np.dtypes) if name.endswith("DType")]
    with open(path, "rb") as f:
        zipped = f.read(4) == b"PK\x03\x04"
    if zipped:
        names = torch.serialization.get_unsafe_globals_in_checkpoint(path)
        allowed = [_numpy_global(name) for name in names]
        refused = [name for name, entry in zip(names, allowed, strict=True) if entry is None]
        if refused:
            raise _refused(path, refused)
    else:
        allowed = [_numpy_global(name) for name in NUMPY_GLOBALS]
    with torch.serialization.safe_globals([*(a for a in allowed if a is not None), *dtypes]):
        try:
            return torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as err:
            match = _REFUSED_GLOBAL.search(str(err))
            if match is None:
                raise
            raise _refused(path, [match.group(1)]) from None


def checkpoint_file(path: str | os.PathLike, what: str = "checkpoint") -> Path:
    """``path`` as a ``Path`` when it is a file, else a ``FileNotFoundError`` naming ``what`` and the path."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path} (weights are never downloaded)")
    return path


def read_checkpoint(path: str | os.PathLike, trusted: bool = False, what: str = "checkpoint") -> Mapping:
    """The checkpoint at ``path`` (:func:`checkpoint_file` names a missing one as ``what``): through
    :func:`safe_load`, or fully unpickled when ``trusted`` (only for a file you trust)."""
    path = checkpoint_file(path, what)
    if trusted:
        return torch.load(path, map_location="cpu", weights_only=False)
    return safe_load(path)


def extract_state_dict(checkpoint: Mapping, path: str | os.PathLike) -> Mapping[str, torch.Tensor]:
    """The weights of an mmengine checkpoint (``{"state_dict": ...}``) or of a bare state dict; ``path`` names
    the file in the error."""
    state = checkpoint.get("state_dict", checkpoint)
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path}: checkpoint: expected a dict of tensors, or a dict with a 'state_dict' of tensors")
    return state


class StateDictMismatch(ValueError):
    """A converted checkpoint does not fit the model: ``missing`` and ``unexpected`` keys, and ``mismatched``
    ones as ``{key: (model shape, checkpoint shape)}``."""

    def __init__(
        self,
        path: str | os.PathLike,
        missing: list[str],
        unexpected: list[str],
        mismatched: dict[str, tuple[tuple[int, ...], tuple[int, ...]]],
        hint: str = "",
    ) -> None:
        self.path, self.missing, self.unexpected, self.mismatched = str(path), missing, unexpected, mismatched
        parts = []
        if missing:
            parts.append(f"{len(missing)} model keys missing from the checkpoint: {_shown(missing)}")
        if unexpected:
            parts.append(f"{len(unexpected)} checkpoint keys the model does not have: {_shown(unexpected)}")
        if mismatched:
            shapes = [f"{k} (model {list(m)}, checkpoint {list(c)})" for k, (m, c) in mismatched.items()]
            parts.append(f"{len(mismatched)} keys of another shape: {_shown(shapes)}")
        super().__init__(f"{path}: the checkpoint does not fit the model; " + "; ".join(parts) + hint)


def _shown(items: list[str]) -> str:
    more = f", ... ({len(items) - SHOWN_KEYS} more)" if len(items) > SHOWN_KEYS else ""
    return ", ".join(items[:SHOWN_KEYS]) + more


def check_state_dict(
    model_state: Mapping[str, torch.Tensor],
    loaded: Mapping[str, torch.Tensor],
    path: str | os.PathLike,
    hint: str = "",
) -> None:
    """Raise :class:`StateDictMismatch` unless ``loaded`` has exactly the keys of ``model_state``, each with its
    shape; the message names the file, every kind of mismatch and its keys (shapes as model vs checkpoint), then
    ``hint``. Call it after mapping the checkpoint's names and dropping what is not part of the network."""
    missing = sorted(k for k in model_state if k not in loaded)
    unexpected = sorted(k for k in loaded if k not in model_state)
    mismatched = {
        k: (tuple(model_state[k].shape), tuple(loaded[k].shape))
        for k in sorted(loaded)
        if k in model_state and tuple(model_state[k].shape) != tuple(loaded[k].shape)
    }
    if missing or unexpected or mismatched:
        raise StateDictMismatch(path, missing, unexpected, mismatched, hint)
