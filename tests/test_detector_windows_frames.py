"""Detector samples cut from the frames in the loader (``pixels="frames"``), the index held as arrays, and the
zoom augmentation of whole frames (issues 25 and 26): known answers on small rendered frames."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from omegaconf import OmegaConf

from synloc_exp.boxes import PAD_VALUE, fit_scale, letterbox, resize_to_fit
from synloc_exp.data import SynLocDataset, SynLocFormatError, write_annotations
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.models import build_datamodule
from synloc_exp.orchestration.specs import model_spec
from synloc_exp.orchestration.stages import stage_key
from synloc_exp.orchestration.validation import ConfigError, validate_config
from synloc_exp.tiling import sahi_grid
from synloc_exp.training.detector.data import DetectorDataModule
from synloc_exp.training.detector.window_cache import WindowCacheSettings, build_window_cache, cache_key
from synloc_exp.training.detector.windows import WindowDataset, zoom_view

GRASS = (40, 140, 50)
PERSON = (230, 30, 30)
SIZE = 160  # detector input side of these tests
# One known person: the rendered rectangle's pixel edges in the 480x270 frame.
BOX = (200, 40, 260, 140)


def render_split(
    root: Path,
    split: str,
    boxes: list[list[tuple[int, int, int, int]]],
    width: int = 480,
    height: int = 270,
    texture: bool = True,
    annotation_scale: int = 1,
    images_root: Path | None = None,
    annotation_file: str | None = None,
) -> None:
    """A split of ``len(boxes)`` PNG frames (lossless, so the test knows every pixel) with red people at the
    given pixel edges on noise (``texture``) or flat grass; the annotation file declares the frames and boxes
    ``annotation_scale`` times as large (2: full-HD frames under 4K annotations)."""
    rng = np.random.default_rng(len(boxes))
    folder = (images_root or root) / split
    folder.mkdir(parents=True, exist_ok=True)
    images, annotations = [], []
    a = annotation_scale
    for i, frame_boxes in enumerate(boxes):
        if texture:
            image = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
        else:
            image = np.empty((height, width, 3), np.uint8)
            image[:] = GRASS
        for x1, y1, x2, y2 in frame_boxes:
            image[y1:y2, x1:x2] = PERSON
            annotations.append(
                {
                    "id": len(annotations) + 1,
                    "image_id": i + 1,
                    "category_id": 1,
                    "bbox": [a * x1, a * y1, a * (x2 - x1), a * (y2 - y1)],
                    "keypoints": [a * (x1 + x2) / 2, a * (y1 + y2) / 2, 2, a * (x1 + x2) / 2, a * y2, 2],
                    "position_on_pitch": [0.0, 0.0],
                }
            )
        name = f"{i:06d}.png"
        assert cv2.imwrite(str(folder / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        images.append(
            {
                "id": i + 1,
                "file_name": name,
                "width": a * width,
                "height": a * height,
                "camera_matrix": [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 10.0]],
                "dist_poly": [0.0, 1.0] + [0.0] * 7,
                "undist_poly": [0.0, 1.0] + [0.0] * 7,
            }
        )
    write_annotations(
        root / "annotations" / (annotation_file or f"{split}.json"), {"images": images, "annotations": annotations}
    )


# People inside a window, cut by the 160 / 0.2 grid's edges (kept clipped or ignored), and at the frame's edge.
PEOPLE = [
    [BOX, (20, 30, 50, 110), (150, 100, 175, 180), (300, 150, 330, 250), (455, 0, 480, 60)],
    [(100, 60, 140, 200), (390, 20, 420, 120)],
]


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("frames")
    render_split(root, "train", PEOPLE)
    render_split(root, "val", PEOPLE[::-1])
    return root


def frame(root: Path, split: str, index: int) -> np.ndarray:
    """The frame as inference decodes it (``SynLocDataset.read_image``: OpenCV, BGR to RGB)."""
    bgr = cv2.imread(str(root / split / f"{index:06d}.png"), cv2.IMREAD_COLOR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def items(folder: Path) -> list[dict]:
    return json.loads((folder / "index.json").read_text())["items"]


# --- pixels="frames": the index alone, and the pixels of inference --------------------------------------


def test_cache_keys_of_the_jpeg_cache_are_those_before_pixels_existed():
    settings = WindowCacheSettings("sahi_crops", 320, 320, 0.2)
    # The key as it was written before the setting existed (window_cache at f5469d6).
    assert cache_key("f", settings) == {
        "version": 1,
        "fingerprint": "f",
        "scale": 1.0,
        "domain": "sahi_crops",
        "input_size": 320,
        "min_visible_fraction": 0.25,
        "min_size": 2.0,
        "jpeg_quality": 95,
        "slice_size": 320,
        "overlap": 0.2,
    }
    frames = cache_key("f", WindowCacheSettings("sahi_crops", 320, 320, 0.2, pixels="frames"))
    assert frames["pixels"] == "frames" and "jpeg_quality" not in frames
    with pytest.raises(ValueError, match="pixels"):
        WindowCacheSettings(pixels="jpeg")


@pytest.mark.parametrize("domain", ["sahi_crops", "full"])
def test_frames_index_decodes_nothing_and_lists_what_the_cache_lists(root, tmp_path, monkeypatch, domain):
    cached = build_window_cache(root, "train", tmp_path, WindowCacheSettings(domain, SIZE, SIZE, 0.2))

    def no_decoding(*args, **kwargs):
        raise AssertionError("the frames index must not decode a frame")

    monkeypatch.setattr(cv2, "imread", no_decoding)
    folder = build_window_cache(root, "train", tmp_path, WindowCacheSettings(domain, SIZE, SIZE, 0.2, pixels="frames"))
    monkeypatch.undo()
    assert folder != cached and sorted(p.name for p in folder.iterdir()) == ["index.json"]
    index = json.loads((folder / "index.json").read_text())
    for frames_item, cache_item in zip(index["items"], items(cached), strict=True):
        position = frames_item.pop("frame_index")
        assert cache_item.pop("file").endswith(".jpg")
        assert frames_item == cache_item
        assert frames_item["frame_file"] == f"{position:06d}.png"


@pytest.mark.parametrize("domain", ["sahi_crops", "full"])
def test_frames_samples_are_the_network_input_of_inference(root, tmp_path, domain):
    """Each evaluation sample equals ``resize_to_fit(frame[y1:y2, x1:x2])`` padded as inference's letterbox, pixel
    for pixel (tolerance 0: the same decoder, window and resize); boxes, ignore regions and meta equal those of
    the JPEG cache of the same settings."""
    settings = WindowCacheSettings(domain, SIZE, SIZE, 0.2)
    frames_folder = build_window_cache(root, "val", tmp_path, replace(settings, pixels="frames"))
    frames = WindowDataset(frames_folder, SIZE, frame_source=SynLocDataset(root, "val"))
    cached = WindowDataset(build_window_cache(root, "val", tmp_path, settings), SIZE)
    assert (
        len(frames)
        == len(cached)
        == sum(len(sahi_grid(480, 270, SIZE, 0.2)) if domain == "sahi_crops" else 1 for _ in PEOPLE)
    )
    for i, item in enumerate(items(frames.folder)):
        x1, y1, x2, y2 = item["window"]
        if domain == "sahi_crops":
            grid = sahi_grid(480, 270, SIZE, 0.2)
            assert [x1, y1, x2, y2] == grid[item["window_index"]].tolist()  # the windows inference cuts
        window = frame(root, "val", item["frame_index"])[y1:y2, x1:x2]
        expected, _ = resize_to_fit(window, SIZE)
        h, w = expected.shape[:2]
        image = frames[i]["image"].permute(1, 2, 0).numpy()
        np.testing.assert_array_equal(image[:h, :w], expected)
        assert (image[h:] == PAD_VALUE).all() and (image[:, w:] == PAD_VALUE).all()
        np.testing.assert_array_equal(image, letterbox(window, SIZE)[0])
        np.testing.assert_array_equal(frames.load(i)[0], expected)
        a, b = frames[i], cached[i]
        np.testing.assert_array_equal(a["boxes"].numpy(), b["boxes"].numpy())
        np.testing.assert_array_equal(a["ignore"].numpy(), b["ignore"].numpy())
        assert a["meta"].keys() == b["meta"].keys()
        for key, value in a["meta"].items():
            np.testing.assert_array_equal(value, b["meta"][key], err_msg=key)
    assert frames.coco_gt() == cached.coco_gt()


def test_frames_at_half_the_annotations_scale_in_another_folder(tmp_path):
    """Full-HD frames under 4K annotation files of another name, in another folder (``scale`` 0.5,
    ``images_root``, ``annotation_files``): the sample is still the window of the decoded frame, resized."""
    data, images = tmp_path / "data", tmp_path / "frames"
    render_split(data, "train", PEOPLE, annotation_scale=2, images_root=images, annotation_file="train_4k.json")
    render_split(data, "val", PEOPLE[:1], annotation_scale=2, images_root=images, annotation_file="val_4k.json")
    kwargs = {
        "train_domain": "sahi_crops",
        "input_size": 96,  # the 160 windows are resized (area filter)
        "slice_size": SIZE,  # the grid in frame pixels: 320 annotation pixels at scale 0.5
        "scale": 0.5,
        "images_root": images,
        "annotation_files": {"train": "train_4k.json", "val": "val_4k.json"},
    }
    frames = DetectorDataModule(data, tmp_path / "cache", pixels="frames", **kwargs).dataset("val")
    cached = DetectorDataModule(data, tmp_path / "cache", **kwargs).dataset("val")
    assert frames.frame_source.image_path(0) == images / "val" / "000000.png"
    assert frames.folder != cached.folder and len(frames) == len(cached) == len(sahi_grid(480, 270, SIZE, 0.2))
    for i, item in enumerate(items(frames.folder)):
        x1, y1, x2, y2 = item["window"]
        expected, _ = resize_to_fit(frame(images, "val", 0)[y1:y2, x1:x2], 96)
        assert expected.shape[:2] == (96, 96)
        np.testing.assert_array_equal(frames.load(i)[0], expected)
        np.testing.assert_array_equal(frames[i]["boxes"].numpy(), cached[i]["boxes"].numpy())
    # The known person at frame pixels (annotation pixels / 2) in the first window holding all of it.
    first = next(
        i for i, item in enumerate(items(frames.folder)) if item["window"][0] <= BOX[0] and item["window"][2] >= BOX[2]
    )
    x1, y1 = items(frames.folder)[first]["window"][:2]
    assert [BOX[0] - x1, BOX[1] - y1, BOX[2] - x1, BOX[3] - y1] in items(frames.folder)[first]["boxes"]


def test_the_frame_source_must_be_the_split_the_index_lists(root, tmp_path):
    folder = build_window_cache(root, "train", tmp_path, WindowCacheSettings("full", SIZE, pixels="frames"))
    with pytest.raises(ValueError, match="index.json: a 'frames' index needs the split it lists"):
        WindowDataset(folder, SIZE)
    with pytest.raises(ValueError, match=r"index.json: field 'split' / 'key.scale': expected .* got 'train'"):
        WindowDataset(folder, SIZE, frame_source=SynLocDataset(root, "val"))
    # Frames moved away after the index was built: the error names the annotation entry, as inference's would.
    ds = WindowDataset(folder, SIZE, frame_source=SynLocDataset(root, "train", images_root=tmp_path / "elsewhere"))
    with pytest.raises(SynLocFormatError, match=r"train\.json: images\[0\]: cannot read image file"):
        ds[0]


# --- the index as arrays --------------------------------------------------------------------------------


@pytest.mark.parametrize("pixels", ["cache", "frames"])
def test_the_index_is_held_as_arrays_with_the_values_of_index_json(root, tmp_path, pixels):
    folder = build_window_cache(
        root, "train", tmp_path, WindowCacheSettings("sahi_crops", SIZE, SIZE, 0.2, pixels=pixels)
    )
    ds = WindowDataset(folder, SIZE, frame_source=SynLocDataset(root, "train"))
    assert not hasattr(ds, "items")
    arrays = dict(vars(ds.index))
    assert all(isinstance(v, np.ndarray) and v.dtype != object for v in arrays.values()), arrays
    assert ds.index.boxes.dtype == ds.index.ignore.dtype == np.float32
    listed = items(folder)
    expected_annotations = []
    for i, item in enumerate(listed):
        meta = ds[i]["meta"]
        assert (meta["image_id"], meta["width"], meta["height"]) == (item["image_id"], item["width"], item["height"])
        assert meta["scale"] == tuple(item["scale"])
        np.testing.assert_array_equal(meta["gt_boxes"], np.asarray(item["boxes"], np.float32).reshape(-1, 4))
        np.testing.assert_array_equal(meta["gt_ignore"], np.asarray(item["ignore"], np.float32).reshape(-1, 4))
        for crowd, group in ((0, item["boxes"]), (1, item["ignore"])):
            for x1, y1, x2, y2 in np.asarray(group, np.float32).astype(np.float64).reshape(-1, 4):
                expected_annotations.append((item["image_id"], crowd, [x1, y1, x2 - x1, y2 - y1]))
    assert sum(len(item["ignore"]) for item in listed) > 0, "the grid cuts no person: the test checks no ignore"
    gt = ds.coco_gt()
    assert [(a["image_id"], a["iscrowd"], a["bbox"]) for a in gt["annotations"]] == expected_annotations
    assert [im["id"] for im in gt["images"]] == [item["image_id"] for item in listed]


# --- the zoom of whole frames ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def flat_frame(tmp_path_factory) -> tuple[Path, np.ndarray]:
    """One flat 480x270 frame with the known person ``BOX`` (exact pixels: PNG)."""
    root = tmp_path_factory.mktemp("flat")
    render_split(root, "train", [[BOX]], texture=False)
    return root, frame(root, "train", 0)


def assert_rendered(view: np.ndarray, box: np.ndarray, band: float) -> None:
    """Pixels whose centre lies ``band`` or more inside the mapped box are the person's colour, those ``band`` or
    more outside it grass, within 1 (the filter's rounding); in between the filter mixes the two."""
    h, w = view.shape[:2]
    cx, cy = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    inside = (cx >= box[0] + band) & (cx <= box[2] - band) & (cy >= box[1] + band) & (cy <= box[3] - band)
    outside = (cx <= box[0] - band) | (cx >= box[2] + band) | (cy <= box[1] - band) | (cy >= box[3] + band)
    assert inside.sum() > 100 and outside.sum() > 100
    assert np.abs(view[inside].astype(int) - PERSON).max() <= 1
    assert np.abs(view[outside].astype(int) - GRASS).max() <= 1


def test_zoom_two_shows_a_third_of_the_frame_at_two_thirds_scale(flat_frame):
    """480x270 at input 160: fit scale 1/3, so zoom 2 is 2/3. The view covers round(160 / (2/3)) = 240 frame
    pixels a side, at origin (0.5, 0.5) from floor(0.5 * (480 - 240 + 1)) = 120, floor(0.5 * (270 - 240 + 1)) =
    15, and is 160 x 160."""
    _, image = flat_frame
    boxes = np.array([BOX, (100, 60, 140, 200), (110, 60, 125, 200)], dtype=np.float64)
    view, kept, ignore, region = zoom_view(image, boxes, np.zeros((0, 4)), SIZE, 2.0, (0.5, 0.5), 0.25, 2.0)
    assert region == (120, 15, 240, 240) and view.shape == (SIZE, SIZE, 3)
    k = 2.0 * fit_scale(480, 270, SIZE)[0]
    assert k == pytest.approx(2 / 3)
    shift = np.array([120, 15, 120, 15])
    np.testing.assert_allclose(kept[0], (np.array(BOX) - shift) * k)  # z * fit_scale * box, shifted by the view
    # Cut by the view's left edge at frame x 120: half of (100, 140) stays (kept, clipped); a third of (110, 125)
    # stays, kept at min_visible_fraction 0.25; nothing is ignored.
    np.testing.assert_allclose(kept[1:], [[0, 45 * k, 20 * k, 185 * k], [0, 45 * k, 5 * k, 185 * k]])
    assert ignore.shape == (0, 4)
    # Tolerance 0: the same area filter on the same 240 x 240 frame region.
    np.testing.assert_array_equal(
        view, cv2.resize(image[15:255, 120:360], None, fx=k, fy=k, interpolation=cv2.INTER_AREA)
    )
    # Against the rendering: the area filter averages each output pixel over the 1.5 frame pixels it covers, so
    # only pixels the mapped edge passes through mix: a band of 1 px.
    assert_rendered(view, kept[0], 1.0)
    # Cut harder (2 of the 20 px of (102, 122) lie right of 120: 10 %): an ignore region.
    _, kept, ignore, _ = zoom_view(
        image, np.array([[102.0, 60, 122, 200]]), np.zeros((0, 4)), SIZE, 2.0, (0.5, 0.5), 0.25, 2.0
    )
    assert kept.shape == (0, 4)
    np.testing.assert_allclose(ignore, [[0, 45 * k, 2 * k, 185 * k]])


def test_zoom_one_is_the_fit_and_zoom_three_the_native_pixels(flat_frame):
    _, image = flat_frame
    boxes = np.array([BOX], dtype=np.float64)
    view, kept, _, region = zoom_view(image, boxes, np.zeros((0, 4)), SIZE, 1.0, (0.7, 0.7), 0.25, 2.0)
    assert region == (0, 0, 480, 270)
    np.testing.assert_array_equal(view, resize_to_fit(image, SIZE)[0])  # exactly the non-zoomed sample
    np.testing.assert_allclose(kept, [np.array(BOX) / 3])
    # Zoom 480 / 160 = 3: 1x pixels, what a 160 SAHI tile shows; origin (0.5, 0.25) -> (int(0.5 * 321),
    # int(0.25 * 111)) = (160, 27).
    view, kept, _, region = zoom_view(image, boxes, np.zeros((0, 4)), SIZE, 3.0, (0.5, 0.25), 0.25, 2.0)
    assert region == (160, 27, 160, 160)
    np.testing.assert_array_equal(view, image[27:187, 160:320])
    np.testing.assert_allclose(kept, [[40, 13, 100, 113]])


def test_zoom_above_the_native_scale_interpolates_bilinearly(flat_frame):
    """Zoom 4.5 is 1.5x the frame pixels: bilinear, whose two taps span one frame pixel, k = 1.5 output
    pixels, so the band where colours mix is k / 2 + 0.5 = 1.25 px around the mapped edges."""
    _, image = flat_frame
    view, kept, _, (x0, y0, cw, ch) = zoom_view(
        image, np.array([BOX], float), np.zeros((0, 4)), SIZE, 4.5, (0.5, 0.22), 0.25, 2.0
    )
    k = 4.5 * fit_scale(480, 270, SIZE)[0]
    assert (cw, ch) == (round(SIZE / k),) * 2 == (107, 107) and view.shape == (SIZE, SIZE, 3)
    assert (x0, y0) == (int(0.5 * (480 - 107 + 1)), int(0.22 * (270 - 107 + 1))) == (187, 36)
    np.testing.assert_allclose(kept, [[13 * k, 4 * k, 73 * k, 104 * k]])
    region = image[y0 : y0 + ch, x0 : x0 + cw]
    np.testing.assert_array_equal(
        view, cv2.resize(region, None, fx=k, fy=k, interpolation=cv2.INTER_LINEAR)[:SIZE, :SIZE]
    )
    assert_rendered(view, kept[0], k / 2 + 0.5)


class StubRng:
    """Draws fixed by the test: ``random`` -> ``value``, ``uniform`` -> its midpoint, ``integers`` -> its low."""

    def __init__(self, value: float) -> None:
        self.value = value

    def random(self, size=None):
        return self.value if size is None else np.full(size, self.value)

    def uniform(self, low=0.0, high=1.0, size=None):
        return (low + high) / 2 if size is None else np.full(size, (low + high) / 2)

    def integers(self, low, high=None):
        return low


def test_a_zoomed_training_sample(flat_frame, tmp_path):
    root, image = flat_frame
    folder = build_window_cache(root, "train", tmp_path, WindowCacheSettings("full", SIZE, pixels="frames"))
    augment = {"train": True, "flip_prob": 0.0, "scale_range": (1.0, 1.0), "hsv_gains": (0, 0, 0)}
    augment["frame_source"] = SynLocDataset(root, "train")
    ds = WindowDataset(folder, SIZE, zoom_prob=1.0, zoom_range=(1.5, 2.5), **augment)
    sample, boxes, ignore = ds._augment(0, StubRng(0.5))  # zoom 2, origin (0.5, 0.5), placed at (0, 0)
    k = 2 / 3
    np.testing.assert_allclose(boxes, [(np.array(BOX) - [120, 15, 120, 15]) * k])
    np.testing.assert_array_equal(
        sample, cv2.resize(image[15:255, 120:360], (SIZE, SIZE), interpolation=cv2.INTER_AREA)
    )
    assert ignore.shape == (0, 4)
    # Without the zoom (drawn above its probability), the sample is the whole frame fit to the input.
    plain, boxes, _ = WindowDataset(folder, SIZE, zoom_prob=0.4, zoom_range=(1.5, 2.5), **augment)._augment(
        0, StubRng(0.5)
    )
    np.testing.assert_array_equal(plain[:90], resize_to_fit(image, SIZE)[0])
    np.testing.assert_allclose(boxes, [np.array(BOX) / 3])


def test_the_zoom_needs_whole_frames_pixels(root, tmp_path):
    cached = build_window_cache(root, "train", tmp_path, WindowCacheSettings("full", SIZE))
    crops = build_window_cache(root, "train", tmp_path, WindowCacheSettings("sahi_crops", SIZE, SIZE, pixels="frames"))
    source = SynLocDataset(root, "train")
    for folder in (cached, crops):
        with pytest.raises(ValueError, match="zoom_prob=0.5 needs the native pixels of whole frames"):
            WindowDataset(folder, SIZE, train=True, zoom_prob=0.5, zoom_range=(1, 3), frame_source=source)
    frames = build_window_cache(root, "train", tmp_path, WindowCacheSettings("full", SIZE, pixels="frames"))
    with pytest.raises(ValueError, match="zoom_range"):
        WindowDataset(frames, SIZE, train=True, zoom_prob=0.5, zoom_range=(0.5, 3), frame_source=source)
    with pytest.raises(ValueError, match=r"pixels must be 'frames' \(detector.data.pixels\)"):
        DetectorDataModule(root, tmp_path, train_domain="full", zoom_prob=0.5)


def test_the_data_module_passes_the_pixels_and_the_zoom(root, tmp_path):
    dm = DetectorDataModule(
        root, tmp_path, "full", input_size=SIZE, pixels="frames", zoom_prob=0.5, zoom_range=(1.0, 3.0)
    )
    dm.setup("fit")
    train, val = dm.datasets["train"], dm.datasets["val"]
    assert (train.pixels, train.zoom_prob, train.zoom_range) == ("frames", 0.5, (1.0, 3.0))
    assert (val.pixels, val.zoom_prob) == ("frames", 0.0)
    assert sorted(p.name for p in train.folder.iterdir()) == ["index.json"]
    # The crop detector is not zoomed: its crops are native pixels already.
    crops = DetectorDataModule(root, tmp_path, "sahi_crops", SIZE, SIZE, pixels="frames", zoom_prob=0.5)
    assert crops.dataset("train").zoom_prob == 0.0


# --- config, validation and stage keys ------------------------------------------------------------------


def _detector_key(overrides: list[str]) -> str:
    class Fingerprints(dict):
        def __missing__(self, split):
            return f"fingerprint-of-{split}"

    return stage_key(model_spec(compose(overrides), "detector", Fingerprints()))


NEW_KEYS = ("pixels", "zoom_prob", "zoom_range")


# The JPEG cache without zoom: the detector data settings as they were before `pixels` and the zoom existed.
AS_BEFORE = ["detector.data.pixels=cache", "detector.data.zoom_prob=0.0", "detector.data.zoom_range=[1.0,1.0]"]


@pytest.mark.parametrize("experiment", ["A1", "C"])
@pytest.mark.parametrize("scale", ["demo", "smoke"])
def test_the_new_settings_at_the_old_behaviour_leave_every_key_as_it_was(experiment, scale):
    base = [f"+experiment={experiment}", f"scale={scale}", *AS_BEFORE]
    before = [*base, *(f"~detector.data.{key}" for key in NEW_KEYS)]  # the config as it was without them
    assert _detector_key(base) == _detector_key(before)


def test_the_pixels_and_the_zoom_reach_the_training_key():
    full, crops = ["+experiment=C", *AS_BEFORE], ["+experiment=A1", *AS_BEFORE]
    frames = ["detector.data.pixels=frames"]
    zoom = [*frames, "detector.data.zoom_prob=0.5", "detector.data.zoom_range=[1.0,3.0]"]
    assert _detector_key(full + frames) != _detector_key(full)
    assert _detector_key(full + zoom) != _detector_key(full + frames)
    assert _detector_key(full + zoom[:2] + ["detector.data.zoom_range=[1.0,2.0]"]) != _detector_key(full + zoom)
    assert _detector_key(crops + zoom) == _detector_key(crops + frames), "the crops are not zoomed"
    assert _detector_key(full + ["detector.data.zoom_range=[1.0,3.0]"]) == _detector_key(full), "zoom off"
    assert _detector_key(full + frames + ["detector.data.jpeg_quality=80"]) == _detector_key(full + frames)


@pytest.mark.parametrize("scale", ["paper", "paper_dryrun"])
def test_paper_scales_cut_the_samples_from_the_frames(scale):
    cfg = compose([f"scale={scale}"])
    assert cfg.detector.data.pixels == "frames" and cfg.detector.data.zoom_prob == 0.0
    demo = compose([]).detector.data  # the demo zooms its whole frames (issue 26), from the frames too
    assert demo.pixels == "frames" and demo.zoom_prob > 0


def test_the_data_module_of_the_config_gets_the_settings(root):
    overrides = ["detector.data.pixels=frames", "detector.data.zoom_prob=0.25", "detector.data.zoom_range=[1.0,2.0]"]
    dm = build_datamodule(compose(["+experiment=C", *overrides]), "detector", root)
    assert dm.cache_settings.pixels == "frames" and dm.zoom == {"zoom_prob": 0.25, "zoom_range": (1.0, 2.0)}


@pytest.mark.parametrize(
    ("overrides", "line"),
    [
        (
            ["+experiment=C", "detector.data.pixels=cache", "detector.data.zoom_prob=0.5"],
            "config key 'detector.data.pixels': expected 'frames' with detector.data.zoom_prob=0.5 (the zoom cuts "
            "the frames' native pixels), got 'cache'",
        ),
        (
            ["detector.data.pixels=jpeg"],
            "config key 'detector.data.pixels': expected one of 'cache', 'frames', got 'jpeg'",
        ),
        (
            ["detector.data.zoom_prob=1.5", "detector.data.pixels=frames"],
            "config key 'detector.data.zoom_prob': expected a number in [0, 1], got 1.5",
        ),
        (
            ["detector.data.zoom_range=[0.5,2.0]"],
            "config key 'detector.data.zoom_range': expected a [low, high] pair with 1 <= low <= high, got [0.5, 2.0]",
        ),
        (
            ["detector.data.zoom_range=[3.0,2.0]"],
            "config key 'detector.data.zoom_range': expected a [low, high] pair with 1 <= low <= high, got [3.0, 2.0]",
        ),
    ],
)
def test_bad_pixels_and_zoom_settings_are_config_errors(overrides, line):
    with pytest.raises(ConfigError) as info:
        validate_config(compose(overrides), overrides=[])
    assert line in info.value.problems


def test_the_zoom_with_frames_validates():
    cfg = compose(
        [
            "+experiment=C",
            "detector.data.pixels=frames",
            "detector.data.zoom_prob=0.5",
            "detector.data.zoom_range=[1.0,3.0]",
        ]
    )
    validate_config(cfg, overrides=[])
    assert OmegaConf.to_container(cfg.detector.data.zoom_range) == [1.0, 3.0]


def test_the_crop_detector_takes_the_jpeg_cache_whatever_the_zoom(root, tmp_path):
    """The zoom acts on whole frames only, so the demo's zoom does not stop a crop detector on the JPEG cache."""
    validate_config(compose(["+experiment=A1", "detector.data.pixels=cache"]), overrides=[])
    crops = DetectorDataModule(root, tmp_path, "sahi_crops", SIZE, SIZE, pixels="cache", zoom_prob=0.5)
    assert crops.dataset("train").zoom_prob == 0.0 and crops.cache_settings.pixels == "cache"
    with pytest.raises(ValueError, match=r"pixels must be 'frames' \(detector.data.pixels\), got 'cache'"):
        DetectorDataModule(root, tmp_path, "full", SIZE, pixels="cache", zoom_prob=0.5)
