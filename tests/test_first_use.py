"""First use on an empty root: every task generates (synthetic) or checks (released data) every split it
will read before any work, so a training that ends with a test evaluation does not fail after training."""

from __future__ import annotations

import pytest

from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.specs import required_splits


@pytest.mark.parametrize("task, model", [("train_detector", "detector"), ("train_pose", "pose")])
def test_a_training_task_on_an_empty_root_trains_and_tests(task, model, tmp_path, cli):
    run_dir = tmp_path / "run"
    done = cli(
        f"task={task}",
        "scale=smoke",
        "logger=none",
        f"paths.data_dir={tmp_path / 'data'}",
        f"paths.cache_dir={tmp_path / 'cache'}",
        f"hydra.run.dir={run_dir}",
        cwd=tmp_path,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    (root,) = [p for p in (tmp_path / "data" / "synthetic").iterdir() if p.is_dir()]
    assert {p.stem for p in (root / "annotations").glob("*.json")} == {"train", "val", "test"}
    # The final test evaluation ran: its metrics are in the job's log.
    assert "- test/" in (run_dir / "__main__.log").read_text()


@pytest.mark.parametrize(
    "overrides, splits",
    [
        (["task=train_detector"], {"train", "val", "test"}),
        (["task=train_pose", "task.evaluate_splits=[val,challenge]"], {"train", "val", "challenge"}),
        (["+experiment=A1"], {"train", "val", "test", "challenge"}),
        (["+experiment=GT"], {"train", "val", "test", "challenge"}),
        (["task=localize", "split=test"], {"test", "train", "val"}),
        (["task=localize", "split=test", "task.detector_checkpoint=a", "task.pose_checkpoint=b"], {"test"}),
        (["task=evaluate", "split=test", "task.predictions=p", "task.val_predictions=v"], {"test", "val"}),
        (["task=inspect_data", "split=challenge"], {"challenge"}),
    ],
)
def test_required_splits_are_every_split_a_task_reads(overrides, splits):
    assert set(required_splits(compose(overrides))) == splits
