"""The stage cache: every expensive stage is keyed by a hash of exactly what it depends on.

``<cache>/<stage>/<key>/`` holds a stage's outputs and, once it has finished, ``stage.json``: the spec it
was built from, its outputs with sha256 checksums, its metrics, wall time and peak memory. A stage
counts as built only when ``stage.json`` exists and every checksum matches, so

- a rerun of a finished stage recomputes nothing;
- a stage being built by another process is waited for (a file lock per key), not duplicated;
- a stage interrupted half way is rebuilt in the same folder, so builders that checkpoint resume;
- a corrupt or missing output (a truncated checkpoint) is detected and the stage rebuilt, never used;
- ``force`` (stage names) rebuilds every stage of those names once per cache, from scratch.

Under DDP every rank runs the experiment (Lightning re-launches the script per rank; SLURM starts one task per
rank). Only global rank 0 locks, decides and writes; the other ranks follow it (:meth:`StageCache.follow`).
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
# Written by rank 0 while it builds a stage that every rank of its job must run (a DDP training).
BUILDER = "builder.json"
FOLLOW_POLL_S = 1.0
# The environment the launchers give a process before any Trainer exists: Lightning's re-launched DDP ranks
# (LOCAL_RANK, NODE_RANK), torchrun (RANK), SLURM (SLURM_PROCID), LSF (JSM_NAMESPACE_RANK).
RANK_ENV = ("RANK", "LOCAL_RANK", "NODE_RANK", "SLURM_PROCID", "JSM_NAMESPACE_RANK")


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


def is_global_zero() -> bool:
    """Whether this process is global rank 0 of a distributed training, or in none."""
    return all(os.environ.get(key, "0") == "0" for key in RANK_ENV)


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

    def lookup(self, name: str, spec: Mapping[str, Any], repair: bool = True) -> StageResult | None:
        """The finished stage if present and intact, else None (a damaged one is reported and, with ``repair``,
        its manifest removed)."""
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
            if repair:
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
        job: str | None = None,
    ) -> StageResult:
        """Return the cached stage or run ``build(folder) -> (outputs {name: path}, metrics)`` under a lock.

        Output paths may be absolute (inside ``folder``) or relative to it. ``build`` is called in the same
        folder after an interruption, so it can resume from what it finds there. ``job``: for a ``build`` that
        every DDP rank must run (a training), what names the job on all its ranks (its output folder).
        """
        if not is_global_zero():
            return self.follow(name, spec, build, job)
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
            if job is not None:
                write_json(folder / BUILDER, {"job": job})
            start = time.perf_counter()
            try:
                with PeakMemory() as memory:
                    outputs, metrics = build(folder)
            finally:
                (folder / BUILDER).unlink(missing_ok=True)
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

    def follow(
        self, name: str, spec: Mapping[str, Any], build: Callable[[Path], Any], job: str | None = None
    ) -> StageResult:
        """A DDP rank other than 0: the stage as rank 0 finds or builds it, without a lock or a write.

        Rank 0 may wait for another job's lock and then find the stage cached, so this rank runs ``build`` (its
        part of the training) only once rank 0 has named ``job`` in the stage's builder file; otherwise it
        waits for the manifest. What its ``build`` returns is dropped: rank 0 keeps the stage. The wait ends
        with an error if the process that started this one (rank 0 after Lightning's re-launch) has ended.
        """
        folder = self.stage_dir(name, spec)
        # A forced stage is rebuilt by rank 0 whatever the cache holds: its old manifest is not the answer.
        forced = job is not None and name in self.force and folder not in self.forced
        parent = os.getppid()
        log.info("stage %s/%s: following rank 0", name, folder.name)
        while True:
            cached = None if forced else self.lookup(name, spec, repair=False)
            if cached is not None:
                self.results.append(cached)
                return cached
            builder = folder / BUILDER
            if job is not None and builder.is_file():
                try:
                    building = read_json(builder).get("job") == job
                except (OSError, ValueError):  # removed or replaced between the two calls
                    building = False
                if building:
                    self.forced.add(folder)
                    build(folder)
                    return StageResult(name, folder.name, folder, {})
            if os.getppid() != parent:
                raise RuntimeError(f"stage {name}/{folder.name}: the process that started this rank has ended")
            time.sleep(FOLLOW_POLL_S)
