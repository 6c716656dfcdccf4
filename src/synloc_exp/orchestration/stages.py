"""The stage cache: every expensive stage is keyed by a hash of exactly what it depends on.

``<cache>/<stage>/<key>/`` holds a stage's outputs and, once it has finished, ``stage.json``: the spec it
was built from, its outputs with sha256 checksums, its metrics, wall time and peak memory. A stage
counts as built only when ``stage.json`` exists and every checksum matches, so

- a rerun of a finished stage recomputes nothing;
- a stage being built by another process is waited for (a file lock per key), not duplicated;
- a stage interrupted half way is rebuilt in the same folder, so builders that checkpoint resume;
- a corrupt or missing output (a truncated checkpoint) is detected and the stage rebuilt, never used;
- ``force`` (stage names) rebuilds every stage of those names once per cache, from scratch.
"""

from __future__ import annotations

import logging
import os
import shutil
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from filelock import FileLock

from synloc_exp.io import config_hash, read_json, sha256_file, write_json

log = logging.getLogger(__name__)

MANIFEST = "stage.json"


@dataclass
class StageResult:
    """A built stage: its folder, output paths by name, metrics, and whether it came from the cache."""

    name: str
    key: str
    dir: Path
    outputs: dict[str, Path]
    metrics: dict[str, float] = field(default_factory=dict)
    cached: bool = False
    wall_s: float = 0.0
    peak_rss_mb: float = 0.0

    def __getitem__(self, output: str) -> Path:
        return self.outputs[output]


class PeakMemory:
    """Samples this process' resident set size in a thread; ``peak_mb`` is the maximum seen."""

    def __init__(self, interval_s: float = 0.2):
        self.interval_s = interval_s
        self.peak_mb = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    @staticmethod
    def rss_mb() -> float:
        try:
            with open("/proc/self/status", encoding="ascii") as handle:
                for line in handle:
                    if line.startswith("VmRSS:"):
                        return int(line.split()[1]) / 1024
        except OSError:
            pass
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def _sample(self) -> None:
        while not self._stop.is_set():
            self.peak_mb = max(self.peak_mb, self.rss_mb())
            self._stop.wait(self.interval_s)

    def __enter__(self) -> PeakMemory:
        self.peak_mb = self.rss_mb()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_mb = max(self.peak_mb, self.rss_mb())


def stage_key(spec: Mapping[str, Any]) -> str:
    return config_hash(spec, length=16)


class StageCache:
    """Builds or reuses stages under ``root``."""

    def __init__(self, root: str | os.PathLike, force: Any = ()):
        self.root = Path(root)
        if isinstance(force, str):
            force = [force]
        self.force = {str(name) for name in (force or ())}
        # Stages rebuilt by ``force`` in this cache's lifetime: each is rebuilt once, then reused.
        self.forced: set[Path] = set()
        self.results: list[StageResult] = []

    def stage_dir(self, name: str, spec: Mapping[str, Any]) -> Path:
        return self.root / name / stage_key(spec)

    def lookup(self, name: str, spec: Mapping[str, Any]) -> StageResult | None:
        """The finished stage if present and intact, else None (a damaged one is reported)."""
        folder = self.stage_dir(name, spec)
        manifest_path = folder / MANIFEST
        if not manifest_path.is_file():
            return None
        try:
            manifest = read_json(manifest_path)
            outputs = {}
            for output, entry in manifest["outputs"].items():
                path = folder / entry["path"]
                if not path.is_file() or sha256_file(path) != entry["sha256"]:
                    raise ValueError(f"output {output!r} ({path}) is missing or fails its checksum")
                outputs[output] = path
        except (ValueError, KeyError, TypeError) as err:
            log.warning("stage %s/%s is damaged (%s): rebuilding it", name, folder.name, err)
            manifest_path.unlink(missing_ok=True)
            return None
        return StageResult(
            name,
            folder.name,
            folder,
            outputs,
            manifest.get("metrics", {}),
            True,
            manifest.get("wall_s", 0.0),
            manifest.get("peak_rss_mb", 0.0),
        )

    def get_or_build(
        self,
        name: str,
        spec: Mapping[str, Any],
        build: Callable[[Path], tuple[Mapping[str, str | os.PathLike], Mapping[str, float]]],
    ) -> StageResult:
        """Return the cached stage or run ``build(folder) -> (outputs {name: path}, metrics)`` under a lock.

        Output paths may be absolute (inside ``folder``) or relative to it. ``build`` is called in the same
        folder after an interruption, so it can resume from what it finds there.
        """
        folder = self.stage_dir(name, spec)
        folder.parent.mkdir(parents=True, exist_ok=True)
        with FileLock(str(folder) + ".lock"):
            if name in self.force and folder not in self.forced:
                log.info("stage %s/%s: forced rebuild", name, folder.name)
                shutil.rmtree(folder, ignore_errors=True)
                self.forced.add(folder)
            else:
                cached = self.lookup(name, spec)
                if cached is not None:
                    log.info("stage %s/%s: cached", name, folder.name)
                    self.results.append(cached)
                    return cached
            folder.mkdir(parents=True, exist_ok=True)
            write_json(folder / "spec.json", spec, indent=1)
            log.info("stage %s/%s: building", name, folder.name)
            start = time.perf_counter()
            with PeakMemory() as memory:
                outputs, metrics = build(folder)
            wall = time.perf_counter() - start
            resolved = {k: (folder / Path(v)).resolve() for k, v in outputs.items()}
            for output, path in resolved.items():
                if folder.resolve() not in path.parents:
                    raise ValueError(f"stage {name}: output {output!r} ({path}) is not inside {folder}")
            manifest = {
                "name": name,
                "key": folder.name,
                "spec": spec,
                "outputs": {
                    k: {"path": str(p.relative_to(folder.resolve())), "sha256": sha256_file(p)}
                    for k, p in resolved.items()
                },
                "metrics": {k: float(v) for k, v in metrics.items()},
                "wall_s": wall,
                "peak_rss_mb": memory.peak_mb,
                "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            }
            write_json(folder / MANIFEST, manifest, indent=1)
        result = StageResult(name, folder.name, folder, resolved, manifest["metrics"], False, wall, memory.peak_mb)
        self.results.append(result)
        return result
