"""``+experiment=NAME``: one experiment end to end (:func:`synloc_exp.orchestration.experiment.run_experiment`)."""

from __future__ import annotations

from omegaconf import DictConfig

from synloc_exp.orchestration.experiment import run_experiment


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    return run_experiment(cfg, tracker)
