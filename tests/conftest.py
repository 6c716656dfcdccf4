"""Shared fixtures: project paths, the shared example scene, tiny SynLoc splits, the devkit, the real CLI."""

from __future__ import annotations

import contextlib
import copy
import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from synloc_exp.data.synthetic import DEFAULT_ARENA_SPLITS

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(__file__).resolve().parents[2] / "shared"
EXAMPLE = SHARED / "synloc-example"

# A tiny split: image ids and annotation ids are distinctive so that a message naming "the entry id" can be
# told apart from one naming an index.
FIRST_IMAGE_ID = 7001
FIRST_ANN_ID = 9001
# A synthetic benchmark of a few 480x270 frames per split, for the release-layout tests (a `data` node).
SMALL_SYNTHETIC = {
    "name": "synthetic",
    "splits": ["train", "val", "test", "challenge"],
    "width": 480,
    "height": 270,
    "num_images": {"train": 4, "val": 2, "test": 2, "challenge": 2},
    "seed": 0,
    "num_arenas": 17,
    "arena_splits": DEFAULT_ARENA_SPLITS,
    "people": [6, 12],
    "workers": 1,
}
# An equidistant (f-theta) lens, r = 0.6 * angle: the two polynomials are exact inverses.
F_THETA = 0.6
DIST_POLY = [0.0] * 7 + [F_THETA, 0.0]
UNDIST_POLY = [0.0] * 7 + [1 / F_THETA, 0.0]


def pytest_collection_modifyitems(config, items):
    if importlib.util.find_spec("sskit") is None:
        skip = pytest.mark.skip(reason="the SynLoc devkit (sskit) is not installed")
        for item in items:
            if "devkit" in item.keywords:
                item.add_marker(skip)


@pytest.fixture(scope="session", autouse=True)
def _isolated_tracking(tmp_path_factory):
    """No test (nor a CLI it starts) writes into the project's mlflow.db or a server from the shell."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}")
        yield


def _blender_camera() -> np.ndarray:
    """A 3x4 [R | t] with det R = -1 (the release's convention): 12 m high, tilted towards the pitch."""
    tilt = np.deg2rad(110.0)
    rotation = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(tilt), -np.sin(tilt)], [0.0, np.sin(tilt), np.cos(tilt)]])
    position = np.array([0.0, -50.0, 12.0])
    return -np.hstack([rotation, (-rotation @ position)[:, None]])


def synthetic_coco(sizes=((64, 48), (80, 60)), people: int = 2) -> dict:
    """A valid annotation dict in the release's form (nested keypoints, no iscrowd), one extra field."""
    camera = _blender_camera()
    images, annotations = [], []
    for i, (width, height) in enumerate(sizes):
        image_id = FIRST_IMAGE_ID + i
        images.append(
            {
                "id": image_id,
                "file_name": f"{i:06d}.jpg",
                "width": width,
                "height": height,
                "camera_matrix": camera.tolist(),
                "dist_poly": list(DIST_POLY),
                "undist_poly": list(UNDIST_POLY),
            }
        )
        for k in range(people):
            x, y = 2.0 + 10 * k, 3.0 + 5 * k
            annotations.append(
                {
                    "id": FIRST_ANN_ID + len(annotations),
                    "image_id": image_id,
                    "category_id": 1,
                    "bbox": [x, y, 8.0, 20.0],
                    "area": 120,
                    "keypoints": [[x + 4.0, y + 10.0, 1], [x + 4.5, y + 19.0, 1]],
                    "keypoints_3d": [[1.0 + k, 2.0, 0.9, 1], [1.0 + k, 2.0, 0, 1]],
                    "position_on_pitch": [1.0 + k, 2.0],
                    "player_type": "player",
                }
            )
    return {"images": images, "annotations": annotations, "categories": [{"id": 1, "name": "person"}]}


def write_image(path: Path, width: int, height: int, rgb=(255, 0, 0)) -> Path:
    """A flat-colour JPEG of the given size (written in BGR order, as OpenCV does)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    bgr = np.empty((height, width, 3), dtype=np.uint8)
    bgr[:] = rgb[::-1]
    assert cv2.imwrite(str(path), bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return path


@pytest.fixture
def coco():
    """``coco(sizes=((64, 48), (80, 60)), people=2)``: a fresh valid annotation dict (release form)."""
    return synthetic_coco


@pytest.fixture
def make_split():
    """``make_split(root, split="val", coco=None, disk_scale=1.0, images_root=None) -> annotation path``.

    Writes ``<root>/annotations/<split>.json`` and a JPEG per image under ``<images_root or root>/<split>/``
    whose size is the declared size times ``disk_scale`` (0.5: the full-HD variant of 4K annotations).
    """

    def make(root: Path, split: str = "val", coco: dict | None = None, disk_scale: float = 1.0, images_root=None):
        coco = copy.deepcopy(coco or synthetic_coco())
        for image in coco["images"]:
            size = round(image["width"] * disk_scale), round(image["height"] * disk_scale)
            write_image(Path(images_root or root) / split / image["file_name"], *size)
        ann_file = Path(root) / "annotations" / f"{split}.json"
        ann_file.parent.mkdir(parents=True, exist_ok=True)
        ann_file.write_text(json.dumps(coco))
        return ann_file

    return make


@pytest.fixture
def sskit():
    """The devkit, with torch computing in float64 (its default dtype is float32) for this test only."""
    sskit = pytest.importorskip("sskit")
    torch = pytest.importorskip("torch")
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield sskit
    torch.set_default_dtype(previous)


@pytest.fixture(scope="session")
def example_dir() -> Path:
    if not (EXAMPLE / "objects.json").is_file():
        pytest.skip(f"the example scene {EXAMPLE} is not available")
    return EXAMPLE


@pytest.fixture(scope="session")
def converted_example(example_dir, tmp_path_factory) -> Path:
    """The example scene converted (in process) to a released-layout root with split ``val``.

    The converter hard-links the frame to the shared read-only original: never write into its images.
    """
    from synloc_exp.data.convert import convert_scenes

    root = tmp_path_factory.mktemp("converted")
    convert_scenes([example_dir], root, "val")
    return root


def run_cli(*args: str, cwd: Path, env: dict | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m synloc_exp ARGS`` in ``cwd``; ``env`` entries override (None removes) the environment."""
    full_env = dict(os.environ)
    for key, value in (env or {}).items():
        if value is None:
            full_env.pop(key, None)
        else:
            full_env[key] = value
    return subprocess.run(
        [sys.executable, "-m", "synloc_exp", *args],
        cwd=cwd,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def run_in_workspace(args, work: Path, timeout: float, db: Path | None = None) -> float:
    """``python -m synloc_exp ARGS`` with its data, cache and outputs under ``work`` and MLflow tracking into
    ``db`` (default ``work/mlflow.db``); asserts that it succeeded and returns its wall time."""
    db = db or work / "mlflow.db"
    paths = [
        f"paths.data_dir={work / 'data'}",
        f"paths.cache_dir={work / 'cache'}",
        f"paths.outputs_dir={work / 'outputs'}",
    ]
    start = time.perf_counter()
    done = run_cli(*args, *paths, cwd=work, env={"MLFLOW_TRACKING_URI": f"sqlite:///{db}"}, timeout=timeout)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-5000:]
    return time.perf_counter() - start


@pytest.fixture(scope="session")
def cli():
    """``cli(*args, cwd=..., env=None)``: the real entry point in a subprocess (see :func:`run_cli`)."""
    return run_cli


@pytest.fixture
def one_torch_thread():
    """One intra-op thread: the float arithmetic, and so the trained weights, depend on the thread count, and
    two threads on a shared two-core machine run an order of magnitude slower than one."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def assert_seeded_by_config():
    """A check of a training function ``trained(name, seed) -> state dict``: the same seed gives the same
    weights after the process's random states have moved (as an earlier stage moves them), another seed
    gives other weights."""
    import torch

    def check(trained) -> None:
        first = trained("first", 0)
        torch.rand(1000), np.random.rand(1000)  # noqa: NPY002 - the global states an earlier stage would move
        again, other = trained("again", 0), trained("other", 1)
        assert all(torch.equal(first[k], again[k]) for k in first)
        assert not all(torch.equal(first[k], other[k]) for k in first)

    return check


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def mlflow_server(command: str, uri: str, cwd: Path) -> Iterator[str]:
    """``mlflow <command>`` (``server`` or ``ui``) on ``uri`` at a free localhost port, one worker; yields its
    base URL once ``/health`` answers, and stops its whole process group (it forks workers) on the way out."""
    port = free_port()
    args = ["--backend-store-uri", uri, "--host", "127.0.0.1", "--port", str(port), "--workers", "1"]
    server = subprocess.Popen(
        [sys.executable, "-m", "mlflow", command, *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=cwd,
        start_new_session=True,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 90
        while True:
            try:
                urllib.request.urlopen(base + "/health", timeout=2)
                break
            except OSError:
                if time.time() > deadline or server.poll() is not None:
                    pytest.fail(f"mlflow {command} did not start")
                time.sleep(0.5)
        yield base
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait(15)
