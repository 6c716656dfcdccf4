"""Sweeps: a parent MLflow run for a Hydra multirun, and the ablation summary written as jobs finish.

``hydra.callbacks.sweep`` (set by the files in ``sweeps/``) points here. Before any job starts, in the
launching process, the parent run is created; its id reaches the jobs through ``SYNLOC_PARENT_RUN_ID`` (the
submitit launcher forwards the environment). After every job the summary is rewritten from the results
the jobs left in the sweep folder, so a failed job still leaves the tables of the others. A sweep stopped
before its end (Ctrl+C, SIGTERM) leaves its parent run KILLED.

At the end, with ``bootstrap.enabled``, the paper's claims (``claims``) are judged on a paired bootstrap of
``bootstrap.split`` from the predictions files and val-chosen thresholds the jobs left (:func:`assess_claims`,
no retraining, no re-detection): ``claims.json`` beside ``summary.md``, its tables in the summary, and
``claim/<id>/diff|lo|hi`` on the parent run.

A sweep over ``seed`` (``sweeps/seeds.yaml``) with more than one seed finished also gets each arm's mean and
spread over the seeds (``seeds/<arm>/<split>/<metric>/mean|std`` on the parent run), and its claims judged
once per seed over that seed's arms (:func:`assess_claims_per_seed`, ``per_seed`` in ``claims.json``).
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hydra.core.utils import JobReturn, JobStatus
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from synloc_exp.data.sources import split_annotation_path
from synloc_exp.evaluation.bootstrap import BootstrapSettings, paired_bootstrap
from synloc_exp.evaluation.claims import Claim, claim_metrics, claimed_metrics, claims_report, settings_dict
from synloc_exp.evaluation.inputs import EvaluationInputError
from synloc_exp.io import atomic_write, read_json, write_json
from synloc_exp.orchestration.runner import sigterm_raises
from synloc_exp.orchestration.tracking import MlflowTracker, git_commit
from synloc_exp.orchestration.validation import config_claims
from synloc_exp.reporting.experiment_report import comparison_figure
from synloc_exp.reporting.summary import claims_over_seeds, render, seed_statistics

log = logging.getLogger(__name__)

PARENT_ENV = "SYNLOC_PARENT_RUN_ID"
RESULT_FILE = "result.json"
CLAIMS_FILE = "claims.json"
SEED_KEY = "seed"
SUMMARY_SPLIT = "test"


def _override_key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def result_label(result: dict, swept: list[str]) -> str:
    """The experiment's name, plus the values of the swept keys other than the experiment itself."""
    values = [o for o in result.get("overrides", []) if _override_key(o) in swept]
    return result["experiment"] + (f" ({', '.join(values)})" if values else "")


def metric_label(label: str) -> str:
    """A job label as MLflow takes it in a metric name (letters, digits, ``_-. :/``): ``A1 (seed=0)`` ->
    ``A1 seed:0``; a plain experiment name is unchanged."""
    return re.sub(r"[^\w.\- :/]", "", label.replace("=", ":"))


def _finished(sweep_dir: Path) -> list[tuple[Path, dict]]:
    """Every finished job's result file and its content, oldest first (a rerun job's label then wins)."""
    paths = sorted(Path(sweep_dir).glob(f"*/{RESULT_FILE}"), key=lambda p: p.stat().st_mtime)
    return [(path, read_json(path)) for path in paths]


def collect_results(sweep_dir: Path, swept: list[str] = ()) -> tuple[dict[str, dict], list[dict], dict[str, dict]]:
    """Per job label: metrics, stage timings, and artifact paths (plus ``job_dir``, the job's folder), from every
    finished job's result file."""
    metrics, stages, outputs = {}, [], {}
    for path, result in _finished(sweep_dir):
        label = result_label(result, swept)
        metrics[label] = result["metrics"]
        stages += [{**s, "experiment": label} for s in result["stages"]]
        outputs[label] = {**result["outputs"], "job_dir": str(path.parent)}
    return metrics, stages, outputs


def _seed_order(seed: str) -> tuple[int, int | str]:
    try:
        return 0, int(seed)
    except ValueError:
        return 1, seed


def seed_arms(sweep_dir: Path, swept: Sequence[str]) -> dict[str, dict[str, str]]:
    """Seed -> arm -> job label (:func:`result_label`) of a sweep whose swept keys include ``seed``, seeds in
    numeric order; the arm is the job's label without its seed (``A1 (seed=1)`` -> ``A1``). Empty when the
    seed is not swept."""
    if SEED_KEY not in swept:
        return {}
    others = [k for k in swept if k != SEED_KEY]
    groups: dict[str, dict[str, str]] = {}
    for _, result in _finished(sweep_dir):
        seed = next((o.split("=", 1)[1] for o in result.get("overrides", []) if _override_key(o) == SEED_KEY), None)
        if seed is not None:
            groups.setdefault(seed, {})[result_label(result, others)] = result_label(result, swept)
    return {seed: groups[seed] for seed in sorted(groups, key=_seed_order)}


def seed_metrics(stats: Mapping[str, Mapping[str, Mapping[str, float]]], split: str = SUMMARY_SPLIT) -> dict:
    """``seeds/<arm>/<split>/<metric>/mean`` and ``/std`` of :func:`~synloc_exp.reporting.summary.seed_statistics`
    for the parent run; a standard deviation from one seed is left out."""
    logged = {}
    for arm, values in stats.items():
        for metric, v in values.items():
            name = f"seeds/{metric_label(arm)}/{split}/{metric}"
            logged[f"{name}/mean"] = v["mean"]
            if math.isfinite(v["std"]):
                logged[f"{name}/std"] = v["std"]
    return logged


def bootstrap_settings(cfg: DictConfig) -> BootstrapSettings:
    b = cfg.bootstrap
    return BootstrapSettings(resamples=int(b.resamples), seed=int(b.seed), level=float(b.level))


@dataclass(frozen=True)
class ArmFiles:
    """One arm's inputs to the paired bootstrap, read from its job folder: the split's predictions file, the
    score threshold chosen on val, the split's annotation file and the box-area reference of its evaluation."""

    predictions: Path
    threshold: float
    gt: Path
    box_area_reference_width: float | None
    metrics: Mapping[str, float]


def arm_files(job_dir: Path, split: str) -> ArmFiles | str:
    """What an experiment's folder (``result.json``, ``config.yaml``, ``predictions_<split>.json``) gives the
    bootstrap of ``split``, or why it gives nothing (a split without ground truth, or not localized)."""
    job_dir = Path(job_dir)
    result_path = job_dir / RESULT_FILE
    if not result_path.is_file():
        raise EvaluationInputError(f"{job_dir}: no {RESULT_FILE}: expected an experiment's output folder")
    result = read_json(result_path)
    if split in result.get("unscored", []):
        return f"{split} has no ground truth, not scored"
    predictions = job_dir / f"predictions_{split}.json"
    if not predictions.is_file():
        return f"no {predictions.name} in {job_dir}"
    threshold = result.get("threshold")
    if not isinstance(threshold, int | float) or isinstance(threshold, bool):
        raise EvaluationInputError(
            f"{result_path}: field 'threshold': expected the score threshold chosen on val (a number), "
            f"got {threshold!r}"
        )
    cfg = OmegaConf.load(job_dir / "config.yaml")
    gt = split_annotation_path(cfg, Path(result["outputs"]["root"]), split)
    width = OmegaConf.select(cfg, "task.box_area_reference_width", default=None)
    return ArmFiles(predictions, float(threshold), gt, None if width is None else float(width), result["metrics"])


def assess_claims(
    job_dirs: Mapping[str, Path],
    claims: Sequence[Claim],
    settings: BootstrapSettings,
    split: str,
    gt: Path | None = None,
) -> dict[str, Any]:
    """The claims judged on one paired bootstrap of ``split`` over the arms' folders (arm -> folder, see
    :func:`arm_files`): the :func:`~synloc_exp.evaluation.claims.claims_report`. ``gt``: the annotation file,
    else the one the first arm was scored on; an arm scored on another file is left out (a resample pairs
    the same frames). Arms left out are noted in the report's ``skipped``."""
    arms, skipped = {}, {}
    for label, job_dir in job_dirs.items():
        files = arm_files(Path(job_dir), split)
        if isinstance(files, str):
            skipped[label] = files
        else:
            arms[label] = files
    reference = Path(gt) if gt is not None else next((a.gt for a in arms.values()), None)
    if gt is None:
        for label in [label for label, a in arms.items() if a.gt.resolve() != reference.resolve()]:
            skipped[label] = f"scored on {arms.pop(label).gt}, not on {reference} like the others"
    bootstrap = None
    if arms:
        log.info("paired bootstrap of %s: %s (%d resamples)", split, ", ".join(arms), settings.resamples)
        bootstrap = paired_bootstrap(
            reference,
            {label: a.predictions for label, a in arms.items()},
            {label: a.threshold for label, a in arms.items()},
            settings,
            metrics=claimed_metrics(claims),
            box_area_reference_width=next(iter(arms.values())).box_area_reference_width,
        )
        _check_points(bootstrap.point, {label: a.metrics for label, a in arms.items()}, split)
    return claims_report(claims, bootstrap, split=split, settings=settings, skipped=skipped)


def assess_claims_per_seed(
    job_dirs: Mapping[str, Mapping[str, Path]],
    claims: Sequence[Claim],
    settings: BootstrapSettings,
    split: str,
) -> dict[str, Any]:
    """The claims judged once per seed (seed -> arm -> folder), each on its own paired bootstrap of ``split`` over
    that seed's arms with the same ``settings`` (:func:`assess_claims`): ``per_seed`` (seed -> claims report) and
    ``over_seeds`` (:func:`~synloc_exp.reporting.summary.claims_over_seeds`)."""
    per_seed = {}
    for seed, arms in job_dirs.items():
        log.info("claims of seed %s", seed)
        per_seed[seed] = assess_claims(arms, claims, settings, split)
    return {
        "split": split,
        "bootstrap": settings_dict(settings),
        "seeds": list(per_seed),
        "over_seeds": claims_over_seeds(per_seed),
        "per_seed": per_seed,
    }


def _check_points(point: Mapping[str, Mapping[str, float]], logged: Mapping[str, Mapping[str, float]], split: str):
    """Warn where the bootstrap's figure on the real split differs from the one the arm's job logged (its
    evaluation ran with other options), so the claims and the summary's tables never disagree unnoticed."""
    for arm, values in point.items():
        for metric, value in values.items():
            job = logged[arm].get(f"{split}/{metric}")
            if job is None or (math.isnan(value) and math.isnan(job)):
                continue
            if not math.isclose(value, job, rel_tol=1e-9, abs_tol=1e-9):
                log.warning("%s %s/%s: %.6f in the bootstrap, %.6f in its result.json", arm, split, metric, value, job)


class SweepTracking(Callback):
    """Parent run + summary for a sweep of experiments."""

    def __init__(self, name: str, tracking_uri: str, experiment_name: str, summary_dir: str, enabled: bool = True):
        self.name = name
        self.tracking_uri = tracking_uri
        self.experiment_name = experiment_name
        self.summary_dir = Path(summary_dir)
        self.enabled = enabled
        self.failed: list[str] = []
        self._until_end = contextlib.ExitStack()

    def __getstate__(self) -> dict[str, Any]:
        # Launchers (submitit, joblib) pickle the callbacks into the jobs; the guard stays in this process.
        return {**self.__dict__, "_until_end": contextlib.ExitStack()}

    def _parent(self) -> MlflowTracker | None:
        run_id = os.environ.get(PARENT_ENV)
        return MlflowTracker.attach(self.tracking_uri, run_id) if (self.enabled and run_id) else None

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        if not self.enabled:
            return

        parent = MlflowTracker.start(
            self.tracking_uri,
            self.experiment_name,
            run_name=f"sweep:{self.name}",
            tags={
                "sweep": self.name,
                "scale": config.get("scale_name", ""),
                "git_commit": git_commit(config.paths.root),
                "sweep_dir": config.hydra.sweep.dir,
            },
        )
        os.environ[PARENT_ENV] = parent.run_id
        log.info("sweep %s: parent run %s (%s)", self.name, parent.run_id, self.tracking_uri)
        # Hydra calls on_multirun_end only after the last job: a stopped sweep closes its parent at exit.
        self._until_end.enter_context(sigterm_raises())
        atexit.register(self._close_stopped)
        self._until_end.callback(atexit.unregister, self._close_stopped)

    def _close_stopped(self) -> None:
        parent = self._parent()
        if parent is not None:
            parent.finish("KILLED")

    def on_job_end(self, config: DictConfig, job_return: JobReturn, **kwargs: Any) -> None:
        if job_return.status == JobStatus.FAILED:
            self.failed.append(str(job_return.overrides))
            parent = self._parent()
            if parent is not None:
                parent.set_tags({"failed_jobs": "; ".join(self.failed)[:5000]})
        self.write_summary(config, final=False)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        self.write_summary(config, final=True)
        parent = self._parent()
        if parent is not None:
            parent.finish("FAILED" if self.failed else "FINISHED")
        self._until_end.close()

    def write_summary(self, config: DictConfig, final: bool) -> Path | None:

        sweep_dir = Path(config.hydra.sweep.dir)
        swept = [k.lstrip("+~") for k in config.hydra.sweeper.params or {} if k.lstrip("+~") != "experiment"]
        metrics, stages, outputs = collect_results(sweep_dir, swept)
        if not metrics:
            return None
        header = {
            "sweep": self.name,
            "scale": str(config.get("scale_name", "")),
            "sweep folder": str(sweep_dir),
            "experiments": ", ".join(metrics),
            "failed jobs": "; ".join(self.failed) or "none",
        }
        submissions = {name: out.get("submissions", {}) for name, out in outputs.items()}
        seeds = seed_arms(sweep_dir, swept)
        seeds = seeds if len(seeds) > 1 else {}
        claims = self._claims(config, sweep_dir, outputs, seeds) if final else None
        text = render(metrics, stages, header, submissions, claims, seeds)
        path = sweep_dir / "summary.md"
        with atomic_write(path) as handle:
            handle.write(text)
        self.summary_dir.mkdir(parents=True, exist_ok=True)
        latest = self.summary_dir / "summary.md"
        # The latest sweep's summary; every earlier one stays in its own sweep folder. Written through a
        # temporary file of its own: parallel jobs (submitit, joblib) each rewrite it as they end.
        with atomic_write(latest) as handle:
            handle.write(text)
        parent = self._parent()
        if parent is not None and final:
            parent.log_artifact(path)
            if claims and ("claims" in claims or "per_seed" in claims):
                parent.log_artifact(sweep_dir / CLAIMS_FILE)
            if claims and "claims" in claims:
                parent.log_metrics(claim_metrics(claims))
            parent.log_metrics(
                {
                    f"{metric_label(name)}/{key}": value
                    for name, values in metrics.items()
                    for key, value in values.items()
                    if key.startswith(f"{SUMMARY_SPLIT}/")
                }
            )
            if seeds:
                parent.log_metrics(seed_metrics(seed_statistics(metrics, seeds, split=SUMMARY_SPLIT)))
            # Under several seeds, Figure 3 shows the first seed's arms.
            first = next(iter(seeds.values()), None)
            self._comparison_figure(parent, {arm: outputs[label] for arm, label in first.items()} if first else outputs)
        log.info("sweep summary: %s", latest)
        return latest

    @staticmethod
    def _claims(
        config: DictConfig, sweep_dir: Path, outputs: dict[str, dict], seeds: Mapping[str, Mapping[str, str]]
    ) -> dict[str, Any] | None:
        """The claims report of the finished sweep, written to ``claims.json``; None when ``bootstrap`` is off.
        Under several ``seeds`` (seed -> arm -> job label) the claims are judged per seed. A bootstrap that
        cannot read the jobs' files leaves the summary without verdicts and says why."""
        if not OmegaConf.select(config, "bootstrap.enabled", default=False):
            return None
        split = str(config.bootstrap.split)
        claims, settings = config_claims(config), bootstrap_settings(config)
        try:
            if seeds:
                report = assess_claims_per_seed(
                    {
                        seed: {arm: Path(outputs[label]["job_dir"]) for arm, label in arms.items()}
                        for seed, arms in seeds.items()
                    },
                    claims,
                    settings,
                    split,
                )
            else:
                report = assess_claims(
                    {name: Path(out["job_dir"]) for name, out in outputs.items()}, claims, settings, split
                )
        except (EvaluationInputError, OSError, ValueError) as err:
            log.error("claims not judged: %s", err)
            return {"split": split, "error": str(err)}
        write_json(sweep_dir / CLAIMS_FILE, report, indent=1)
        return report

    @staticmethod
    def _comparison_figure(parent: MlflowTracker, outputs: dict[str, dict]) -> None:
        """The paper's Figure 3: far-touchline detections of C, B2 and A1 side by side."""

        figure = comparison_figure({name: outputs[name] for name in ("C", "B2", "A1") if name in outputs})
        if figure is not None:
            parent.log_figure(figure, "figure3_far_touchline.png")
