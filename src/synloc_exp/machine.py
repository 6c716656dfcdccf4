"""The machine a run computes on: its CPU kernels pinned to one instruction set, and what every run records.

The same commit and seed trained other demo models on an AVX2-only CPU than on an AVX-512 one (issue 26):
torch's own vectorized kernels (ATen), oneDNN's convolutions and MKL's matrix products each pick their code
path from the CPU, and each path rounds differently. Each of the three knobs alone changes a short training's
weights on an AVX-512 machine (``docs/results.md``), so :func:`pin_cpu_kernels` sets all three before torch
loads:

- ``ATEN_CPU_CAPABILITY=avx2``: ATen's kernels (``torch.backends.cpu.get_cpu_capability()`` reports it);
- ``ONEDNN_MAX_CPU_ISA=AVX2``: oneDNN (``torch.backends.mkldnn``, the CPU convolutions) uses no AVX-512;
- ``MKL_CBWR=AVX2,STRICT``: MKL's conditional numerical reproducibility on its AVX2 branch, strict mode
  (bitwise the same whatever the data's alignment); with a fixed thread count MKL documents the same results
  on every Intel CPU with AVX2.

Every x86-64 machine of the demo's kind has AVX2, so under the pin they all run the same code paths. What
the pin does not cover: oneDNN's blocking follows the CPU's cache sizes, and ATen's parallel reductions the
thread count (the demo fixes it); AMD CPUs run MKL's AVX2 branch too but are not checked here. A value the
user sets in the environment wins; ``SYNLOC_CPU_KERNELS=native`` leaves every kernel to the CPU (fastest, not
portable). The pin only acts in a process that has not loaded torch yet: the entry point calls it first.

This module imports nothing heavy at import time, so the entry point can call it before torch exists.
"""

from __future__ import annotations

import logging
import os
import platform
import sys
from collections.abc import MutableMapping

log = logging.getLogger(__name__)

MODE_VARIABLE = "SYNLOC_CPU_KERNELS"
MODES = ("avx2", "native")
PINNED = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_CBWR": "AVX2,STRICT"}


def pin_cpu_kernels(environ: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """Set :data:`PINNED` in ``environ`` (default ``os.environ``) unless the user set a value or asked for
    ``SYNLOC_CPU_KERNELS=native``; returns the values in force. Warns when torch is already loaded (the
    kernels it picked stay)."""
    env = os.environ if environ is None else environ
    mode = env.get(MODE_VARIABLE, "avx2").strip().lower()
    if mode not in MODES:
        raise ValueError(f"environment variable {MODE_VARIABLE}: expected one of {MODES}, got {mode!r}")
    if mode == "avx2":
        if "torch" in sys.modules and environ is None:
            log.warning("torch is loaded before the CPU kernels were pinned: its kernels stay the CPU's own")
        for name, value in PINNED.items():
            env.setdefault(name, value)
    return {name: env.get(name, "") for name in PINNED}


def cpu_kernels() -> dict[str, str]:
    """The CPU code paths this process computes with: torch's ATen capability as torch reports it (what the pin
    got, or the CPU's own when torch loaded first), and oneDNN's and MKL's settings. Part of every stage key: a
    model trained under other kernels is another model."""
    import torch

    return {
        "aten": torch.backends.cpu.get_cpu_capability(),
        "onednn_max_isa": os.environ.get("ONEDNN_MAX_CPU_ISA", "native"),
        "mkl_cbwr": os.environ.get("MKL_CBWR", "native"),
    }


def _cpuinfo(field: str) -> str | None:
    """The first ``field`` of ``/proc/cpuinfo`` (its value after the colon), or None where there is none."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            for line in handle:
                if line.startswith(field):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_flags() -> set[str]:
    """The instruction-set flags the CPU reports (``avx2``, ``avx512f``, ...); empty where unknown."""
    return set((_cpuinfo("flags") or "").split())


def machine_tags() -> dict[str, str]:
    """What a run records of its machine (MLflow tags ``machine.*``): CPU model and cores, whether it has
    AVX-512, the kernels torch dispatches to and the pinned variables, torch's version, the GPU."""
    import torch

    flags = cpu_flags()
    tags = {
        "machine.cpu": _cpuinfo("model name") or platform.processor() or platform.machine(),
        "machine.cores": str(os.cpu_count() or 0),
        "machine.cpu_avx512": str("avx512f" in flags).lower(),
        "machine.cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "machine.cpu_kernels": ",".join(f"{k}={os.environ.get(k, '')}" for k in PINNED),
        "machine.torch": torch.__version__,
        "machine.gpu": "none",
    }
    if torch.cuda.is_available():
        names = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
        tags["machine.gpu"] = f"{len(names)}x {names[0]}"
    return tags
