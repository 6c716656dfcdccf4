"""What pinning the CPU kernels to AVX2 costs (``synloc_exp.machine``): optimizer steps of the demo's detector
(batch 16 at 320) and pose model (batch 64 at 64x96), from the same seed, in child processes under each
kernel setting, side by side. The weight hashes show which knobs change the numbers on this CPU."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from synloc_exp.machine import MODE_VARIABLE, PINNED

CHILD = Path(__file__).with_name("cpu_kernels_child.py")
STEPS = 6
SETTINGS = {
    "native": {MODE_VARIABLE: "native"},
    "pinned (avx2)": {MODE_VARIABLE: "avx2"},
}


def measure(extra: dict[str, str]) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in PINNED and k != MODE_VARIABLE} | extra
    env.setdefault("OMP_NUM_THREADS", str(min(2, os.cpu_count() or 1)))
    out = subprocess.run([sys.executable, str(CHILD), str(STEPS)], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(report) -> None:
    results = {label: measure(extra) for label, extra in SETTINGS.items()}
    for label, r in results.items():
        print(f"  {label}: torch kernels {r['capability']}, weights {r['detector_hash']} / {r['pose_hash']}")
        report(f"demo detector step, {label}", r["detector_s"], "s")
        report(f"demo pose step, {label}", r["pose_s"], "s")
    native, pinned = results["native"], results["pinned (avx2)"]
    report("detector step: pinned / native", pinned["detector_s"] / native["detector_s"], "x")
    report("pose step: pinned / native", pinned["pose_s"] / native["pose_s"], "x")
    same = native["detector_hash"] == pinned["detector_hash"] and native["pose_hash"] == pinned["pose_hash"]
    print(f"  the pin {'leaves the weights unchanged' if same else 'changes the weights'} on this CPU")
