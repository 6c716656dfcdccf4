"""Sweeps: a parent MLflow run for a Hydra multirun, and the ablation summary written as jobs finish.

``hydra.callbacks.sweep`` (set by the files in ``sweeps/``) points here. Before any job starts, in the
launching process, the parent run is created; its id reaches the jobs through ``SYNLOC_PARENT_RUN_ID`` (the
submitit launcher forwards the environment). After every job the summary is rewritten from the results
the jobs left in the sweep folder, so a failed job still leaves the tables of the others. A sweep stopped
before its end (Ctrl+C, SIGTERM) leaves its parent run KILLED.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
from pathlib import Path
from typing import Any

from hydra.core.utils import JobReturn, JobStatus
from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from synloc_exp.io import atomic_write, read_json
from synloc_exp.orchestration.runner import sigterm_raises
from synloc_exp.orchestration.tracking import MlflowTracker, git_commit
from synloc_exp.reporting.experiment_report import comparison_figure
from synloc_exp.reporting.summary import render

log = logging.getLogger(__name__)

PARENT_ENV = "SYNLOC_PARENT_RUN_ID"
RESULT_FILE = "result.json"


def result_label(result: dict, swept: list[str]) -> str:
    """The experiment's name, plus the values of the swept keys other than the experiment itself."""
    values = [o for o in result.get("overrides", []) if o.split("=", 1)[0].lstrip("+~") in swept]
    return result["experiment"] + (f" ({', '.join(values)})" if values else "")


def collect_results(sweep_dir: Path, swept: list[str] = ()) -> tuple[dict[str, dict], list[dict], dict[str, dict]]:
    """Per job label: metrics, stage timings, and artifact paths, from every finished job's result file."""
    metrics, stages, outputs = {}, [], {}
    for path in sorted(sweep_dir.glob(f"*/{RESULT_FILE}"), key=lambda p: p.stat().st_mtime):
        result = read_json(path)
        label = result_label(result, swept)
        metrics[label] = result["metrics"]
        stages += [{**s, "experiment": label} for s in result["stages"]]
        outputs[label] = result["outputs"]
    return metrics, stages, outputs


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
        text = render(metrics, stages, header, submissions)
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
            parent.log_metrics(
                {
                    f"{name}/{key}": value
                    for name, values in metrics.items()
                    for key, value in values.items()
                    if key.startswith("test/")
                }
            )
            self._comparison_figure(parent, outputs)
        log.info("sweep summary: %s", latest)
        return latest

    @staticmethod
    def _comparison_figure(parent: MlflowTracker, outputs: dict[str, dict]) -> None:
        """The paper's Figure 3: far-touchline detections of C, B2 and A1 side by side."""

        figure = comparison_figure({name: outputs[name] for name in ("C", "B2", "A1") if name in outputs})
        if figure is not None:
            parent.log_figure(figure, "figure3_far_touchline.png")
