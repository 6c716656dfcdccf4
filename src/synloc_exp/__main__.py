"""``python -m synloc_exp [task=NAME | +experiment=NAME] [overrides]``: the one entry point.

compose (Hydra) -> open the MLflow run (resolved config as params and artifact, git commit, tags) ->
call the task's plain function ``fn(cfg, tracker) -> metrics`` -> log the metrics. A failure marks the
run FAILED with the error before re-raising; the output folder is printed either way. Known bad input (a
malformed file, a bad setting, a missing file) ends with its message alone on stderr and exit status 2; the
traceback is kept for ``HYDRA_FULL_ERROR=1``.
"""

from __future__ import annotations

import logging
import os
import sys

from synloc_exp.machine import pin_cpu_kernels

pin_cpu_kernels()  # before anything loads torch: the same CPU kernels on every x86-64 machine (machine.py)

import hydra  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from synloc_exp.orchestration.config import register_resolvers  # noqa: E402
from synloc_exp.orchestration.paths import config_dir  # noqa: E402
from synloc_exp.orchestration.runner import BAD_INPUT_ERRORS, BAD_INPUT_EXIT_CODE, run_task  # noqa: E402

log = logging.getLogger("synloc_exp")


@hydra.main(config_path=str(config_dir()), config_name="config", version_base="1.3")
def _hydra_main(cfg: DictConfig) -> float | None:
    try:
        metrics = run_task(cfg)
    except BAD_INPUT_ERRORS as err:
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        print(f"error: {err}", file=sys.stderr)
        sys.exit(BAD_INPUT_EXIT_CODE)
    objective = cfg.get("objective")
    return metrics.get(objective) if objective else None


def main() -> None:
    register_resolvers()
    _hydra_main()


if __name__ == "__main__":
    sys.exit(main())
