"""``make bench``: run every ``benchmarks/bench_*.py`` (or the named ones) and print their figures.

Each file defines ``run(report)``; ``report(name, value, unit)`` records one figure. Figures measured side
by side (ours against a reference) are printed with their ratio by the file itself, as a figure in "x".
The table is also written to ``outputs/bench/latest.json``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import platform
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent


def load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(names: list[str]) -> int:
    files = sorted(HERE.glob("bench_*.py"))
    if names:
        files = [f for f in files if any(n in f.stem for n in names)]
    import torch

    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"threads {torch.get_num_threads()}, cuda {torch.cuda.is_available()}"
    )
    rows, failures = [], 0
    for path in files:
        area = path.stem.removeprefix("bench_")
        print(f"\n== {area}")
        start = time.perf_counter()

        def report(name: str, value: float, unit: str, _area=area) -> None:
            rows.append({"area": _area, "name": name, "value": float(value), "unit": unit})
            print(f"  {name:<58} {value:>14.4g} {unit}", flush=True)

        try:
            load(path).run(report)
        except Exception:
            failures += 1
            traceback.print_exc()
        print(f"  ({time.perf_counter() - start:.1f} s)")
    out = HERE.parent / "outputs" / "bench" / "latest.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".part")
    tmp.write_text(json.dumps(rows, indent=1))
    os.replace(tmp, out)
    print(f"\nwrote {out}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
