"""The side environment of ``make upstream-venv`` (mmpose 1.3.2, mmdet 3.3.0) as the upstream tests use it.

The tests run in the project venv; what needs mmpose or mmdet runs in the side venv's Python as a script from
``tools/upstream/`` that writes its results (checkpoints saved by mmengine, inputs, outputs) into a folder.
Without the side venv every test marked ``upstream`` skips, saying how to build it.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

UPSTREAM_PYTHON = Path(os.environ.get("SYNLOC_UPSTREAM_PYTHON", "/tmp/venv-upstream/bin/python"))
TOOLS = Path(__file__).resolve().parents[1] / "tools" / "upstream"

requires_upstream = pytest.mark.skipif(
    not UPSTREAM_PYTHON.exists(), reason=f"no upstream venv at {UPSTREAM_PYTHON} (make upstream-venv)"
)


def run_upstream(script: str, *args: str, timeout: float = 600) -> None:
    """Run ``tools/upstream/<script>`` with the side venv's Python; a failure shows its output."""
    proc = subprocess.run(
        [str(UPSTREAM_PYTHON), str(TOOLS / script), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=TOOLS,
        env={**os.environ, "PYTHONPATH": str(TOOLS)},
    )
    assert proc.returncode == 0, f"{script} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"


def relative_error(ours: torch.Tensor, theirs: np.ndarray) -> float:
    """``max |ours - theirs| / max |theirs|``, in ``ours``' dtype."""
    reference = torch.from_numpy(theirs).to(ours.dtype)
    return float((ours - reference).abs().max() / reference.abs().max())
