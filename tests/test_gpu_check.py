"""``make gpu-check`` (tools/gpu_check.py) runs end to end on a CPU at tiny sizes, and reports what it promises."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "gpu_check.py"
TINY = [
    "--cpu-steps=1",
    "--cpu-warmup=1",
    "--det-preset=tiny",
    "--det-size=128",
    "--pose-preset=t",
    "--pose-size=48x64",
    "--frame-size=640x360",
    "--slice=320",
    "--max-detections=2",
]
ROWS = {
    ("detector_train", "steps_per_s"),
    ("detector_train", "samples_per_s"),
    ("pose_train", "steps_per_s"),
    ("pose_train", "samples_per_s"),
    ("baat_4k", "frames_per_s"),
    ("baat_4k", "detect_frames_per_s"),
}


@pytest.fixture(scope="module")
def gpu_check():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cpu_only_run_writes_every_cpu_figure(gpu_check, tmp_path, capsys):
    out = tmp_path / "latest.json"
    assert gpu_check.main(["--cpu-only", *TINY, f"--out={out}"]) == 0
    report = json.loads(out.read_text())
    assert {"torch", "cpu_count", "cuda_available"} <= set(report["device"])
    rows = {(r["figure"], r["metric"]): r for r in report["table"]}
    assert set(rows) == ROWS
    for row in rows.values():
        assert set(row) == {"figure", "metric", "unit", "gpu", "cpu", "gpu_over_cpu", "gpu_peak_mib"}
        assert row["gpu"] is None and row["cpu"] > 0
    figures = report["figures"]
    assert figures["detector_train"]["cpu"]["loss_finite"] and figures["pose_train"]["cpu"]["loss_finite"]
    assert figures["baat_4k"]["cpu"]["boxes_per_frame"] <= 2
    assert report["settings"]["tiling"]["strategy"] == "baat"
    assert "frames/s" in capsys.readouterr().out


def test_without_a_gpu_the_cpu_column_is_still_measured(gpu_check, tmp_path, monkeypatch, capsys):
    def stub(args, device, *rest):
        return {"steps_per_s": 2.0, "samples_per_s": 2.0, "frames_per_s": 1.0, "detect_frames_per_s": 1.0}

    monkeypatch.setattr(gpu_check.torch.cuda, "is_available", lambda: False)
    for name in ("detector_train", "pose_train"):
        monkeypatch.setattr(gpu_check, name, stub)
    monkeypatch.setattr(gpu_check, "make_frames", lambda args, folder, count: None)
    monkeypatch.setattr(gpu_check, "baat_rate", lambda args, dataset, device: stub(args, device))
    assert gpu_check.main([*TINY, f"--out={tmp_path / 'r.json'}"]) == 2
    assert "no CUDA device" in capsys.readouterr().out
    table = json.loads((tmp_path / "r.json").read_text())["table"]
    assert {(r["figure"], r["metric"]) for r in table} == ROWS and all(r["cpu"] > 0 for r in table)


def test_table_puts_the_gpu_beside_the_cpu(gpu_check):
    figures = {
        "detector_train": {"gpu": {"steps_per_s": 8.0, "samples_per_s": 64.0, "peak_gpu_mib": 900.0}},
        "baat_4k": {"gpu": {"frames_per_s": 3.0}, "cpu": {"frames_per_s": 0.5, "detect_frames_per_s": 1.0}},
    }
    figures["detector_train"]["cpu"] = {"steps_per_s": 0.5, "samples_per_s": 0.5}
    rows = {(r["figure"], r["metric"]): r for r in gpu_check.table_rows(figures)}
    assert rows["detector_train", "samples_per_s"]["gpu_over_cpu"] == 128.0
    assert rows["detector_train", "steps_per_s"]["gpu_peak_mib"] == 900.0
    assert rows["baat_4k", "frames_per_s"]["gpu_over_cpu"] == 6.0
    assert rows["baat_4k", "detect_frames_per_s"]["gpu"] is None
