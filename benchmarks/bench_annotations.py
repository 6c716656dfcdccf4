"""Annotation files of the release's size (issue 25): parse, validation and dataset construction, time and memory.

The released train file lists 42.5K 4K frames with about 16 people each. A file of that shape
(``SYNLOC_BENCH_ANN_IMAGES`` frames, default 42500, x 16 people) is written into a temporary folder by
replicating one rendered 4K frame's image record and annotations with new ids, in the release's form
(nested keypoints, ``keypoints_3d``, no ``iscrowd``; the synthetic generator's ``player_type`` and
``visibility`` too). Each side is measured in a fresh interpreter, so that its memory is that of one parse:

- ``dicts``, the layout before issue 25: ``normalize_annotations`` (a deep copy) and ``validate_annotations``
  per entry (what ``load_annotations`` did), then the per-frame lists of dicts ``SynLocDataset`` held.
- ``columns``: :func:`~synloc_exp.data.format.annotation_table` (the parse, the checks on the columns, the
  columns), ``SynLocDataset`` on it, a second ``SynLocDataset`` of the same split (the process's cache), and
  ``load_annotations`` (the mutable dict it builds from the cached table).

Memory: the peak RSS above the interpreter's after its imports (VmHWM, reset through /proc/self/clear_refs),
the RSS still held while the dataset lives, and the private memory a forked data-loader worker gains by
reading every frame's annotations and running a full garbage-collector pass (the pages it copies).
"""

from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

NUM_IMAGES = int(os.environ.get("SYNLOC_BENCH_ANN_IMAGES", "42500"))
PEOPLE = 16
RENDERED = 20  # people in the rendered frame; each image record takes 16 of them, in turn
UHD = (3840, 2160)


def write_release_file(folder: Path, num_images: int) -> Path:
    """``<folder>/annotations/train.json``: ``num_images`` copies of one rendered 4K frame, 16 people each."""
    import numpy as np

    from synloc_exp.data.synthetic import SceneSettings, render_frame
    from synloc_exp.data.synthetic.arenas import make_arena
    from synloc_exp.data.synthetic.build import image_record

    arena = make_arena(0, 0)
    settings = SceneSettings(people=(RENDERED, RENDERED), bystanders=(0, 0), near_side=(0, 0), supersample=1)
    _, people = render_frame(arena, *UHD, np.random.default_rng(0), settings)
    if len(people) < PEOPLE:
        raise RuntimeError(f"the rendered frame shows {len(people)} people, expected at least {PEOPLE}")
    # One record's json without its ids, so that a copy is a string format.
    bodies = [json.dumps(person, default=float)[1:] for person in people]
    image = json.dumps(image_record(0, arena, *UHD))
    head = '{"id": 0, "file_name": "000000.jpg", '
    if not image.startswith(head):
        raise RuntimeError(f"unexpected image record layout: {image[:80]}")
    image_body = image[len(head) :]
    path = folder / "annotations" / "train.json"
    path.parent.mkdir(parents=True)
    with open(path, "w", encoding="utf-8") as out:
        out.write('{"images": [')
        out.write(", ".join(f'{{"id": {i}, "file_name": "{i:06d}.jpg", {image_body}' for i in range(num_images)))
        out.write('], "annotations": [')
        for i in range(num_images):
            start = i * PEOPLE
            records = (f'{{"id": {start + k}, "image_id": {i}, {bodies[(i + k) % len(bodies)]}' for k in range(PEOPLE))
            out.write((", " if i else "") + ", ".join(records))
        out.write('], "categories": [{"id": 1, "name": "person"}]}')
    return path


# ---- the measuring interpreter ---------------------------------------------------------------------------


def _status_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"/proc/self/status: no field {field}")


def _reset_peak() -> None:
    Path("/proc/self/clear_refs").write_text("5")  # VmHWM := VmRSS


def _private_mb() -> float:
    text = Path("/proc/self/smaps_rollup").read_text()
    return sum(int(line.split()[1]) for line in text.splitlines() if line.startswith("Private_")) / 1024


def _worker_private_mb(read_all) -> tuple[float, float]:
    """(MB, s): what a forked worker copies from this process while it calls ``read_all()`` and collects."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(read_end)
        before = _private_mb()
        start = time.perf_counter()
        read_all()
        seconds = time.perf_counter() - start
        gc.collect()
        os.write(write_end, json.dumps([_private_mb() - before, seconds]).encode())
        os._exit(0)
    os.close(write_end)
    with os.fdopen(read_end) as handle:
        message = handle.read()
    os.waitpid(pid, 0)
    return tuple(json.loads(message))


def _dicts(path: Path) -> dict[str, float]:
    from synloc_exp.data.dataset import scale_coco
    from synloc_exp.data.format import normalize_annotations, validate_annotations
    from synloc_exp.io import read_json

    figures = {}
    start = time.perf_counter()
    raw = read_json(path)
    figures["parse_s"] = time.perf_counter() - start
    figures["parsed_mb"] = _status_mb("VmRSS")
    start = time.perf_counter()
    data = normalize_annotations(raw, str(path))
    del raw
    validate_annotations(data, str(path))
    figures["checks_s"] = time.perf_counter() - start
    # SynLocDataset's constructor before issue 25, line for line.
    start = time.perf_counter()
    annotation_size = {im["id"]: (im["width"], im["height"]) for im in data["images"]}
    coco = scale_coco(data, 1.0)
    images = sorted(coco["images"], key=lambda im: im["id"])
    by_image: dict[int, list[dict]] = {im["id"]: [] for im in images}
    for ann in coco["annotations"]:
        by_image[ann["image_id"]].append(ann)
    figures["dataset_s"] = time.perf_counter() - start
    del data
    gc.collect()
    figures["held_mb"] = _status_mb("VmRSS")

    def read_all():
        for image in images:
            sum(a["bbox"][2] for a in by_image[image["id"]])

    figures["worker_mb"], figures["read_all_s"] = _worker_private_mb(read_all)
    figures["peak_mb"] = _status_mb("VmHWM")
    figures["frames"] = len(annotation_size)
    return figures


def _columns(path: Path) -> dict[str, float]:
    import synloc_exp.data.format as fmt
    from synloc_exp.data.dataset import SynLocDataset

    figures = {"parse_s": 0.0}
    read_json = fmt.read_json

    def timed(source):
        start = time.perf_counter()
        out = read_json(source)
        figures["parse_s"] += time.perf_counter() - start
        figures["parsed_mb"] = _status_mb("VmRSS")
        return out

    fmt.read_json = timed
    start = time.perf_counter()
    figures["table_mb"] = fmt.annotation_table(path).nbytes / 2**20
    figures["checks_s"] = time.perf_counter() - start - figures["parse_s"]
    start = time.perf_counter()
    dataset = SynLocDataset(path.parents[1], "train")
    figures["dataset_s"] = time.perf_counter() - start
    start = time.perf_counter()
    SynLocDataset(path.parents[1], "train")
    figures["reopen_s"] = time.perf_counter() - start
    gc.collect()
    figures["held_mb"] = _status_mb("VmRSS")

    def read_all():
        for index in range(len(dataset)):
            sum(a["bbox"][2] for a in dataset.annotations(index))

    figures["worker_mb"], figures["read_all_s"] = _worker_private_mb(read_all)
    figures["peak_mb"] = _status_mb("VmHWM")
    start = time.perf_counter()
    fmt.load_annotations(path)
    figures["load_s"] = time.perf_counter() - start
    return figures


JOBS = {"dicts": _dicts, "columns": _columns}


def child(job: str, path: str) -> None:
    """Run one side in this (fresh) interpreter and print its figures as json; memory above the baseline."""
    import synloc_exp.data.dataset  # noqa: F401  (the baseline holds what both sides import)

    gc.collect()
    base = _status_mb("VmRSS")
    _reset_peak()
    figures = JOBS[job](Path(path))
    for key in ("parsed_mb", "held_mb", "peak_mb"):
        figures[key] -= base
    print(json.dumps(figures))


def measure(job: str, path: Path) -> dict[str, float]:
    done = subprocess.run(
        [sys.executable, __file__, job, str(path)], capture_output=True, text=True, check=False, timeout=600
    )
    if done.returncode:
        raise RuntimeError(f"bench_annotations {job}: exit {done.returncode}\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def run(report) -> None:
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        path = write_release_file(Path(folder), NUM_IMAGES)
        report(f"annotation file: {NUM_IMAGES} 4K frames x {PEOPLE} people", path.stat().st_size / 2**20, "MB")
        report("writing it (render one frame, replicate)", time.perf_counter() - start, "s")
        sides = {"before (dicts)": measure("dicts", path), "after (columns)": measure("columns", path)}
        for name, side in sides.items():
            report(f"{name}: json parse", side["parse_s"], "s")
            report(f"{name}: RSS of the parsed json", side["parsed_mb"], "MB")
            report(f"{name}: normalization + validation (+ columns)", side["checks_s"], "s")
            report(f"{name}: SynLocDataset given the loaded file", side["dataset_s"], "s")
            side["total_s"] = side["parse_s"] + side["checks_s"] + side["dataset_s"]
            report(f"{name}: SynLocDataset from the file, in all", side["total_s"], "s")
            if "reopen_s" in side:
                report(f"{name}: a second SynLocDataset of the split (parsed once)", side["reopen_s"], "s")
            report(f"{name}: peak RSS above the interpreter", side["peak_mb"], "MB")
            report(f"{name}: RSS held while the dataset lives", side["held_mb"], "MB")
            if "table_mb" in side:
                report(f"{name}: of which the table's columns (nbytes)", side["table_mb"], "MB")
            report(f"{name}: forked worker: private MB after reading every frame + gc", side["worker_mb"], "MB")
            report(f"{name}: forked worker: reading every frame's annotations", side["read_all_s"], "s")
            if "load_s" in side:
                report(f"{name}: load_annotations of the cached file (a mutable dict)", side["load_s"], "s")
        before, after = sides.values()
        for key, what in (("total_s", "dataset from the file"), ("held_mb", "RSS held"), ("worker_mb", "worker")):
            report(f"before / after: {what}", before[key] / max(after[key], 1e-9), "x")


if __name__ == "__main__":
    child(sys.argv[1], sys.argv[2])
