"""``task=fetch_weights``: the published files downloaded with their SHA-256 prefix checked, to a temporary name
renamed into place, a matching file kept, a different one refused; and no download anywhere else.

The downloads are of a fake checkpoint over ``file://`` (no network at test time): the registry entry is
pointed at it with the fake's own hash prefix."""

from __future__ import annotations

import dataclasses
import hashlib
import re
from pathlib import Path

import pytest

from synloc_exp.orchestration import weights
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.tracking import NullTracker
from synloc_exp.orchestration.weights import PUBLISHED, WeightsMismatch, fetch
from synloc_exp.tasks import fetch_weights

SRC = Path(__file__).resolve().parents[1] / "src" / "synloc_exp"
NAME = "rtmpose_x_body7_halpe26_384x288"
CONTENT = b"not really a checkpoint, but bytes with a hash"


@pytest.fixture
def mirror(tmp_path, monkeypatch):
    """A folder holding a fake of the file ``NAME``; its registry entry points there, with the fake's hash."""
    folder = tmp_path / "mirror"
    folder.mkdir()
    published = PUBLISHED[NAME]
    (folder / published.file_name).write_bytes(CONTENT)
    fake = dataclasses.replace(
        published,
        url=(folder / published.file_name).as_uri(),
        sha256_prefix=hashlib.sha256(CONTENT).hexdigest()[:8],
    )
    monkeypatch.setitem(PUBLISHED, NAME, fake)
    return folder


def _task(overrides: list[str], out_dir: Path):
    return compose(["task=fetch_weights", f"paths.weights_dir={out_dir}", "task.progress=false", *overrides])


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") or p.suffix in (".part", ".partial"))


def test_the_registry_is_what_openmmlab_and_ultralytics_publish():
    openmmlab = {name: entry for name, entry in PUBLISHED.items() if entry.licence == "Apache-2.0"}
    assert set(openmmlab) == {f"rtmdet_{size}_coco" for size in ("tiny", "s", "m", "l", "x")} | {NAME}
    for name, entry in openmmlab.items():
        assert entry.name == name and entry.model in ("detector", "pose")
        assert entry.url.startswith("https://download.openmmlab.com/") and entry.url.endswith("/" + entry.file_name)
        assert re.fullmatch(r"[0-9a-f]{8}", entry.sha256_prefix)
        assert f"-{entry.sha256_prefix}" in entry.file_name  # OpenMMLab's name carries the hash prefix
        assert entry.zoo_page.startswith("https://github.com/open-mmlab/")
    ultralytics = {name: entry for name, entry in PUBLISHED.items() if entry.licence == "AGPL-3.0"}
    assert set(ultralytics) == {f"yolo26{size}_coco" for size in "nsmlx"}
    assert set(openmmlab) | set(ultralytics) == set(PUBLISHED)
    for entry in ultralytics.values():
        assert entry.model == "detector" and entry.sha256_prefix is None
        assert entry.url == f"{weights.ULTRALYTICS_ASSETS}/{entry.file_name}"


@pytest.mark.extras
def test_the_yolo26_urls_are_where_ultralytics_itself_fetches_them():
    """ultralytics' ``attempt_download_asset`` takes a known asset from its default release of the assets repo."""
    pytest.importorskip("ultralytics")
    import inspect

    from synloc_exp.models.yolo26 import import_ultralytics

    import_ultralytics()
    from ultralytics.utils import downloads

    release = inspect.signature(downloads.attempt_download_asset).parameters["release"].default
    assert (
        weights.ULTRALYTICS_ASSETS == f"https://github.com/{downloads.GITHUB_ASSETS_REPO}/releases/download/{release}"
    )
    for entry in PUBLISHED.values():
        if entry.licence == "AGPL-3.0":
            assert entry.file_name in downloads.GITHUB_ASSETS_NAMES


def test_weights_published_without_a_hash_download_unchecked_and_are_kept(tmp_path):
    source = tmp_path / "mirror" / "yolo26n.pt"
    source.parent.mkdir()
    source.write_bytes(b"ultralytics weights")
    entry = PUBLISHED["yolo26n_coco"]
    target = tmp_path / "weights" / entry.file_name
    target.parent.mkdir()
    assert fetch(entry, target, url=source.as_uri(), progress=False)
    assert target.read_bytes() == b"ultralytics weights"
    target.write_bytes(b"another file")  # no hash to tell: kept as it is, never overwritten
    assert not fetch(entry, target, url=source.as_uri(), progress=False)
    assert target.read_bytes() == b"another file"


def test_the_task_file_downloads_into_the_weights_folder_by_default():
    task = compose(["task=fetch_weights"]).task
    assert task.out_dir == compose([]).paths.weights_dir and task.names is None and task.base_url is None


def test_a_named_file_is_downloaded_then_kept(mirror, tmp_path):
    out = tmp_path / "weights"
    cfg = _task([f"task.names=[{NAME}]"], out)
    assert fetch_weights.run(cfg, NullTracker()) == {"weights/downloaded": 1.0, "weights/present": 0.0}
    target = out / PUBLISHED[NAME].file_name
    assert target.read_bytes() == CONTENT and _leftovers(out) == []
    before = target.stat().st_mtime_ns
    assert fetch_weights.run(cfg, NullTracker()) == {"weights/downloaded": 0.0, "weights/present": 1.0}
    assert target.stat().st_mtime_ns == before


def test_base_url_and_per_name_urls_override_the_published_url(mirror, tmp_path, monkeypatch):
    monkeypatch.setitem(PUBLISHED, NAME, dataclasses.replace(PUBLISHED[NAME], url="https://unreachable.invalid/x"))
    fetch_weights.run(
        _task([f"task.names=[{NAME}]", f"task.base_url={mirror.as_uri()}/"], tmp_path / "a"), NullTracker()
    )
    assert (tmp_path / "a" / PUBLISHED[NAME].file_name).read_bytes() == CONTENT
    url = (mirror / PUBLISHED[NAME].file_name).as_uri()
    fetch_weights.run(_task([f"task.names=[{NAME}]", f"+task.urls.{NAME}={url}"], tmp_path / "b"), NullTracker())
    assert (tmp_path / "b" / PUBLISHED[NAME].file_name).read_bytes() == CONTENT


def test_a_present_file_with_another_hash_is_refused_and_left_as_it_was(mirror, tmp_path):
    out = tmp_path / "weights"
    out.mkdir()
    target = out / PUBLISHED[NAME].file_name
    target.write_bytes(b"a different file")
    with pytest.raises(WeightsMismatch, match="left as it is") as info:
        fetch_weights.run(_task([f"task.names=[{NAME}]"], out), NullTracker())
    assert str(target) in str(info.value) and PUBLISHED[NAME].sha256_prefix in str(info.value)
    assert target.read_bytes() == b"a different file" and _leftovers(out) == []


def test_a_download_with_the_wrong_hash_leaves_nothing_behind(mirror, tmp_path, monkeypatch):
    monkeypatch.setitem(PUBLISHED, NAME, dataclasses.replace(PUBLISHED[NAME], sha256_prefix="00000000"))
    out = tmp_path / "weights"
    with pytest.raises(WeightsMismatch, match="00000000"):
        fetch(PUBLISHED[NAME], out / PUBLISHED[NAME].file_name, progress=False)
    assert list(out.iterdir()) == []


def test_a_failed_download_leaves_nothing_behind(tmp_path):
    out = tmp_path / "weights"
    missing = (tmp_path / "nowhere.pth").as_uri()
    with pytest.raises(OSError):
        fetch(PUBLISHED[NAME], out / PUBLISHED[NAME].file_name, url=missing, progress=False)
    assert list(out.iterdir()) == []


def test_without_names_the_files_the_config_names_are_fetched_where_it_names_them(mirror, tmp_path):
    elsewhere = tmp_path / "elsewhere" / PUBLISHED[NAME].file_name
    cfg = _task([f"++pose.init_checkpoint={elsewhere}", "++detector.init_checkpoint=null"], tmp_path / "weights")
    fetch_weights.run(cfg, NullTracker())
    assert elsewhere.read_bytes() == CONTENT and not (tmp_path / "weights").exists()


def test_without_names_a_config_naming_no_published_file_fails(tmp_path):
    with pytest.raises(ValueError, match="task.names"):
        fetch_weights.run(
            _task(["++pose.init_checkpoint=null", "++detector.init_checkpoint=null"], tmp_path), NullTracker()
        )
    with pytest.raises(ValueError, match=NAME):
        fetch_weights.run(_task([f"++pose.init_checkpoint={tmp_path / 'own.pth'}"], tmp_path), NullTracker())


def test_an_unknown_name_lists_the_registered_ones(tmp_path):
    with pytest.raises(ValueError, match="rtmdet_m_coco"):
        fetch_weights.run(_task(["task.names=[rtmdet_x]"], tmp_path), NullTracker())


def test_the_runner_reads_no_data_for_it(mirror, tmp_path):
    """Fetching weights needs neither the released data (scale=paper) nor the synthetic benchmark."""
    from synloc_exp.orchestration.runner import run_task

    cfg = _task(
        [
            f"task.names=[{NAME}]",
            "logger=none",
            "data=synloc",
            f"data.root={tmp_path / 'not_downloaded'}",
            f"paths.data_dir={tmp_path / 'data'}",
            f"paths.output_dir={tmp_path / 'run'}",
        ],
        tmp_path / "weights",
    )
    assert run_task(cfg)["weights/downloaded"] == 1.0
    assert not (tmp_path / "data").exists()


def test_nothing_but_the_fetch_task_downloads():
    """The only download in the package is :func:`weights.fetch`, and only ``task=fetch_weights`` calls it:
    no other task, and so no test of one, reaches the network."""
    downloading = re.compile(
        r"download_url_to_file|load_state_dict_from_url|urlopen\(|^\s*(import|from) (urllib|requests|torch\.hub)\b",
        re.MULTILINE,
    )
    fetching = re.compile(r"\bfetch\b\s*[(,]|import[^\n]*\bfetch\b")
    found = {
        path.relative_to(SRC).as_posix(): (bool(downloading.search(text)), bool(fetching.search(text)))
        for path in SRC.rglob("*.py")
        if (text := path.read_text())
    }
    assert [p for p, (down, _) in found.items() if down] == ["orchestration/weights.py"]
    assert [p for p, (_, fetches) in found.items() if fetches and p != "orchestration/weights.py"] == [
        "tasks/fetch_weights.py"
    ]
    assert Path(weights.__file__).resolve() == SRC / "orchestration" / "weights.py"
