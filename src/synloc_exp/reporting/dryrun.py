"""What each stage of a sweep cost: peak memory, disk, and seconds per optimizer step, crop and frame.

``make paper-dryrun`` runs the seven-arm ablation at ``scale=paper_dryrun`` and then
``python -m synloc_exp.reporting.dryrun <sweep folder> --cache-dir <cache>``, which prints one row per stage the
sweep used (a stage shared by several arms once) and writes the figures as JSON. Every figure is read from what
the run left: the jobs' ``result.json`` (which stages each arm used, built or cached), each stage's manifest
``<cache>/stages/<name>/<key>/stage.json`` (wall time, peak RSS, metrics, spec) and folder, and, for a
training's fit time, the ``<model>/train_wall_s`` metric of the MLflow run named in the stage's ``run.json``.

What each figure divides:

- peak RSS: the sweep process' resident set while the stage was built (sampled every 0.2 s, so it includes
  what the process held before the stage); a cached stage shows the figures of the run that built it.
- disk: the bytes of the files under the stage's folder; the crop caches and the dataset are listed apart.
- training, s / step: the fit's wall time (``trainer.fit``: crop caches, validation and checkpoint writes
  included) over the optimizer steps (``<model>/global_step``); without the MLflow metric the stage's wall
  time (the fit, its export and the run's records) over the steps, marked ``stage``.
- detect, s / crop: the detect seconds (frame decoding, the detector, BAAT's growth, merging) over the
  detector's inputs: the windows, plus the whole frame where the strategy also runs it (BAAT's coarse pass,
  SAHI's full-frame pass); s / frame: the same seconds over the frames.
- localize, s / crop: the pose seconds (crops cut, the network twice for the flip test, decoding) over the
  boxes of the stage's detections; s / frame: the localize seconds (decoding, pose, ray casting) over the
  frames.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from synloc_exp.io import read_json, write_json
from synloc_exp.reporting.summary import _table

log = logging.getLogger(__name__)

RESULT_FILE = "result.json"
MANIFEST = "stage.json"
TRAINED_MODEL = {"train_detector": "detector", "train_pose": "pose"}
MB = 1024**2


def folder_bytes(folder: Path) -> int:
    """The bytes of every regular file under ``folder`` (0 where it does not exist); links are not followed."""
    total = 0
    for directory, _, files in os.walk(folder):
        for name in files:
            path = Path(directory, name)
            if path.is_file() and not path.is_symlink():
                total += path.stat().st_size
    return total


def job_results(sweep_dir: Path) -> tuple[list[dict], list[str]]:
    """The finished jobs' result files in job order, and the job folders without one (failed or unfinished)."""

    def order(folder: Path) -> tuple[int, str]:
        number = folder.name.split("_", 1)[0]
        return (int(number) if number.isdigit() else sys.maxsize, folder.name)

    jobs = sorted((p for p in sweep_dir.iterdir() if p.is_dir() and not p.name.startswith(".")), key=order)
    results, missing = [], []
    for job in jobs:
        if (job / RESULT_FILE).is_file():
            results.append(read_json(job / RESULT_FILE))
        elif (job / ".hydra").is_dir():
            missing.append(job.name)
    return results, missing


def detector_inputs(spec: Mapping, metrics: Mapping) -> float:
    """The images a detect stage gave the detector: its windows, plus one whole frame per frame where the
    strategy runs it too (BAAT's coarse pass, SAHI's full-frame pass); 0 for ground-truth boxes."""
    tiling = spec.get("tiling") or {}
    strategy, frames = tiling.get("strategy"), metrics.get("frames", 0.0)
    if strategy == "gt":
        return 0.0
    whole = strategy == "baat" or (strategy == "sahi" and tiling.get("full_frame_pass"))
    return metrics.get("windows_per_frame", 0.0) * frames + (frames if whole else 0.0)


def detection_boxes(stages_dir: Path, detect_key: str) -> int | None:
    """The boxes in a detect stage's detections file (the crops its localize stages pose); None when absent."""
    manifest_path = stages_dir / "detect" / detect_key / MANIFEST
    if not manifest_path.is_file():
        return None
    entry = read_json(manifest_path)["outputs"]["detections"]
    frames = read_json(stages_dir / "detect" / detect_key / entry["path"])
    return sum(len(frame["boxes"]) for frame in frames)


def _ratio(numerator: float | None, denominator: float | None) -> float | None:
    return numerator / denominator if numerator is not None and denominator else None


def stage_figures(sweep_dir: Path, cache_dir: Path, fit_seconds: Mapping[str, float] | None = None) -> dict[str, Any]:
    """Per stage the sweep used (each once, in the order the arms first used it), its costs and throughput.

    ``fit_seconds``: a training stage's fit wall time by stage key (:func:`mlflow_fit_seconds`). Returns
    ``{"experiments", "missing_jobs", "stages", "caches", "datasets", "totals"}``; each stage holds ``stage``,
    ``key``, ``split``, ``built_by`` (the arm that built it, None: an earlier run), ``used_by``, ``wall_s``,
    ``peak_rss_mb``, ``disk_bytes`` and, by kind, ``steps``, ``seconds_per_step`` with ``step_basis``
    (``fit`` or ``stage``), ``crops``, ``seconds_per_crop``, ``frames``, ``seconds_per_frame``."""
    fit_seconds = fit_seconds or {}
    stages_dir = Path(cache_dir) / "stages"
    results, missing = job_results(Path(sweep_dir))
    rows: dict[tuple[str, str], dict[str, Any]] = {}
    for result in results:
        for used in result["stages"]:
            row = rows.setdefault(
                (used["stage"], used["key"]),
                {"stage": used["stage"], "key": used["key"], "built_by": None, "used_by": [], **_costs(used)},
            )
            row["used_by"].append(result["experiment"])
            if not used["cached"]:
                row["built_by"] = result["experiment"]
    for row in rows.values():
        row.update(_stage_figures(stages_dir, row, fit_seconds))
    groups = sorted(p for p in Path(cache_dir).glob("*") if p.is_dir() and p.name != "stages")
    caches = [
        {"folder": f"{group.name}/{entry.name}", "disk_bytes": folder_bytes(entry)}
        for group in groups
        for entry in sorted(p for p in group.iterdir() if p.is_dir())
    ]
    roots = dict.fromkeys(r["outputs"]["root"] for r in results if r.get("outputs", {}).get("root"))
    datasets = [{"folder": root, "disk_bytes": folder_bytes(Path(root))} for root in roots]
    built = [row for row in rows.values() if row["built_by"] is not None]
    totals = {
        "built_stages_wall_s": sum(row["wall_s"] for row in built),
        "peak_rss_mb": max((row["peak_rss_mb"] for row in rows.values()), default=0.0),
        "cache_disk_bytes": folder_bytes(Path(cache_dir)),
        "dataset_disk_bytes": sum(d["disk_bytes"] for d in datasets),
    }
    return {
        "experiments": [r["experiment"] for r in results],
        "missing_jobs": missing,
        "stages": list(rows.values()),
        "caches": caches,
        "datasets": datasets,
        "totals": totals,
    }


def _costs(used: Mapping) -> dict[str, float]:
    return {"wall_s": float(used["wall_s"]), "peak_rss_mb": float(used["peak_rss_mb"])}


def _stage_figures(stages_dir: Path, row: Mapping, fit_seconds: Mapping[str, float]) -> dict[str, Any]:
    """The figures of one stage read from its folder (its manifest's, where the result file's are cached)."""
    folder = stages_dir / row["stage"] / row["key"]
    out: dict[str, Any] = {"disk_bytes": folder_bytes(folder), "split": None}
    if not (folder / MANIFEST).is_file():
        log.warning(
            "stage %s/%s has no manifest under %s: only its wall time and RSS", row["stage"], row["key"], folder
        )
        return out
    manifest = read_json(folder / MANIFEST)
    spec, metrics = manifest.get("spec", {}), manifest.get("metrics", {})
    out.update(split=spec.get("split"), wall_s=float(manifest["wall_s"]), peak_rss_mb=float(manifest["peak_rss_mb"]))
    if row["stage"] in TRAINED_MODEL:
        model = TRAINED_MODEL[row["stage"]]
        steps = metrics.get(f"{model}/global_step")
        seconds, basis = (fit_seconds[row["key"]], "fit") if row["key"] in fit_seconds else (out["wall_s"], "stage")
        out.update(steps=steps, seconds_per_step=_ratio(seconds, steps), step_basis=basis)
    elif row["stage"] == "detect":
        crops = detector_inputs(spec, metrics)
        out.update(
            crops=crops,
            seconds_per_crop=_ratio(metrics.get("seconds"), crops),
            frames=metrics.get("frames"),
            seconds_per_frame=_ratio(metrics.get("seconds"), metrics.get("frames")),
        )
    elif row["stage"] == "localize":
        crops = detection_boxes(stages_dir, spec["detections"]) if spec.get("pose") else None
        out.update(
            crops=crops,
            seconds_per_crop=_ratio(metrics.get("seconds_pose"), crops),
            frames=metrics.get("frames"),
            seconds_per_frame=_ratio(metrics.get("seconds"), metrics.get("frames")),
        )
    return out


def mlflow_fit_seconds(tracking_uri: str, cache_dir: Path) -> dict[str, float]:
    """The fit wall time (``<model>/train_wall_s``) of every training stage under ``cache_dir``, by stage key,
    from the MLflow run its ``run.json`` names; a stage whose run or metric cannot be read is left out (with a
    warning), and its stage wall time stands in."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri)
    out = {}
    for stage, model in TRAINED_MODEL.items():
        metric = f"{model}/train_wall_s"
        for record in sorted((Path(cache_dir) / "stages" / stage).glob("*/run.json")):
            try:
                value = client.get_run(read_json(record)["run_id"]).data.metrics.get(metric)
            except Exception as err:  # noqa: BLE001 - an unreadable record, a run or server gone: no fit time
                log.warning("%s: no %s at %s (%s)", record.parent, metric, tracking_uri, err)
                continue
            if value is not None:
                out[record.parent.name] = float(value)
    return out


def _cell(value, form: str) -> str:
    return "--" if value is None else form.format(value)


def _step(seconds: float | None, basis: str | None) -> str | None:
    """Seconds per step, marked where the stage's wall time stands in for the fit's."""
    if seconds is None:
        return None
    return f"{seconds:.2f}" + (" (stage)" if basis == "stage" else "")


STAGE_COLUMNS = (
    ("stage", "stage", "{}"),
    ("split", "split", "{}"),
    ("key", "key", "{}"),
    ("built by", "built_by", "{}"),
    ("used by", "used_by", "{}"),
    ("wall (s)", "wall_s", "{:.1f}"),
    ("peak RSS (MB)", "peak_rss_mb", "{:.0f}"),
    ("disk (MB)", "disk_mb", "{:.2f}"),
    ("steps", "steps", "{:.0f}"),
    ("s / step", "step", "{}"),
    ("crops", "crops", "{:.0f}"),
    ("s / crop", "seconds_per_crop", "{:.3f}"),
    ("frames", "frames", "{:.0f}"),
    ("s / frame", "seconds_per_frame", "{:.2f}"),
)
LEGEND = (
    "peak RSS: the sweep process while the stage was built; disk: the files under the stage's folder",
    "s / step: fit wall time / optimizer steps (`stage`: the stage's wall time, no fit time recorded)",
    "detect: crops = detector inputs (windows + whole frames); s / crop and s / frame of the detect seconds",
    "localize: crops = boxes posed (flip test: two passes each), s / crop of the pose seconds; s / frame of "
    "the localize seconds",
)


def render(figures: Mapping[str, Any], wall_s: float | None = None) -> str:
    """The figures of :func:`stage_figures` as markdown: the stage table, the other folders, the totals."""
    rows = []
    for stage in figures["stages"]:
        values = {
            **stage,
            "built_by": stage["built_by"] or "earlier run",
            "used_by": ", ".join(stage["used_by"]),
            "disk_mb": stage["disk_bytes"] / MB,
            "step": _step(stage.get("seconds_per_step"), stage.get("step_basis")),
        }
        rows.append([_cell(values.get(key), form) for _, key, form in STAGE_COLUMNS])
    other = [[c["folder"], f"{c['disk_bytes'] / MB:.2f}"] for c in figures["caches"] + figures["datasets"]]
    totals = figures["totals"]
    lines = [
        f"- experiments: {', '.join(figures['experiments']) or 'none'}",
        f"- jobs without a result: {', '.join(figures['missing_jobs']) or 'none'}",
        f"- built stages' wall time: {totals['built_stages_wall_s']:.1f} s"
        + ("" if wall_s is None else f" (the whole sweep: {wall_s:.0f} s)"),
        f"- peak RSS: {totals['peak_rss_mb']:.0f} MB",
        f"- disk: cache {totals['cache_disk_bytes'] / MB:.1f} MB, dataset {totals['dataset_disk_bytes'] / MB:.1f} MB",
    ]
    parts = [
        "## Stages: memory, disk and time per step, crop and frame",
        _table([label for label, _, _ in STAGE_COLUMNS], rows),
        "\n".join(f"- {line}" for line in LEGEND),
        "## Crop caches and data",
        _table(["folder", "disk (MB)"], other),
        "## Totals",
        "\n".join(lines),
    ]
    return "\n\n".join(parts) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweep_dir", type=Path, help="the sweep folder (hydra.sweep.dir: one folder per job)")
    parser.add_argument("--cache-dir", type=Path, required=True, help="the sweep's paths.cache_dir")
    parser.add_argument("--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI"), help="for the fit times")
    parser.add_argument("--json", type=Path, default=None, help="where to write the figures (<sweep>/dryrun.json)")
    parser.add_argument("--wall-s", type=float, default=None, help="the whole sweep's wall time, to print beside")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    fit = mlflow_fit_seconds(args.tracking_uri, args.cache_dir) if args.tracking_uri else {}
    figures = stage_figures(args.sweep_dir, args.cache_dir, fit)
    figures["totals"]["sweep_wall_s"] = args.wall_s
    out = write_json(args.json or args.sweep_dir / "dryrun.json", figures, indent=1)
    print(render(figures, args.wall_s), end="")
    print(f"figures: {out}")
    return 1 if figures["missing_jobs"] or not figures["experiments"] else 0


if __name__ == "__main__":
    sys.exit(main())
