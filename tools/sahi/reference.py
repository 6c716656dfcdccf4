"""SAHI 0.12.8's own sliced prediction with the project's detector, run by the side venv of ``make sahi-venv``.

    python tools/sahi/reference.py predict JOB_DIR
    python tools/sahi/reference.py grid SIZES.json OUT.json

``predict`` reads what ``tools/sahi/bridge.py`` wrote into ``JOB_DIR`` (``frames.npz``: ``warmup`` and
``frame_<i>`` RGB uint8 arrays; ``detector.pt``: an RTMDet's constructor arguments and state dict;
``settings.json``) and runs ``sahi.predict.get_sliced_prediction`` on every frame, once per SAHI ``batch_size``
asked for, through :class:`SynLocDetectionModel`: a ``sahi.models.base.DetectionModel`` whose inference is
the project's own letterbox, network and decode (``synloc_exp.inference.detector.detect``), so that SAHI's
slicing, shifting and merging are all that differ from the project's B1 arm. It writes ``sahi_results.npz``
(``b<batch>_f<i>_boxes`` (N, 4) xyxy frame pixels, ``b<batch>_f<i>_scores`` (N,), in SAHI's output order),
``sahi_slices.npz`` (``f<i>``: the windows SAHI's ``slice_image`` cut, (S, 4) xyxy) and ``sahi_run.json``
(seconds of each timed loop, the network inputs per frame, SAHI's version and postprocess backend).

Each loop over the frames is timed here, after the model is loaded and after one warm-up call on ``warmup`` (one
slice-sized image) at that batch size, ``rounds`` times; the best round is the figure. Neither process start nor
model load is in it.

``grid`` writes ``sahi.slicing.get_slice_bboxes`` for each ``{"width", "height", "slice_size", "overlap"}`` of
``SIZES.json`` (a slice or overlap may be a ``[w, h]`` pair) to ``OUT.json``, as a list of window lists.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import sahi
import torch
from sahi.models.base import DetectionModel
from sahi.postprocess.backends import resolve_backend
from sahi.predict import get_sliced_prediction
from sahi.prediction import ObjectPrediction
from sahi.slicing import get_slice_bboxes, slice_image
from sahi.utils.compatibility import fix_full_shape_list, fix_shift_amount_list

from synloc_exp.inference.detector import detect
from synloc_exp.models.rtmdet import RTMDet

CATEGORY = {"0": "person"}


class SynLocDetectionModel(DetectionModel):
    """The project's detector behind SAHI's model interface.

    ``perform_batch_inference`` runs the images through one network forward per call, letterboxed and decoded
    exactly as the project's detector does (score floor ``confidence_threshold``, per-image NMS at
    ``nms_iou``, at most ``max_detections``); ``perform_inference`` is the one-image case, which SAHI's
    full-frame pass uses. ``inputs`` counts the images sent through the network.
    """

    def __init__(self, net: RTMDet, input_size: int, nms_iou: float, max_detections: int, confidence_threshold: float):
        self.input_size = input_size
        self.nms_iou = nms_iou
        self.max_detections = max_detections
        self.inputs = 0
        super().__init__(
            model=net, device="cpu", confidence_threshold=confidence_threshold, category_mapping=dict(CATEGORY)
        )

    def set_model(self, model, **kwargs) -> None:
        self.model = model.eval()

    def perform_inference(self, image: np.ndarray) -> None:
        self.perform_batch_inference([image])

    def perform_batch_inference(self, images: list[np.ndarray]) -> None:
        # Inference happens here (not deferred to convert_original_predictions), so _batch_images stays None and
        # SAHI converts the whole batch in one call.
        self._original_predictions = detect(
            self.model,
            images,
            self.input_size,
            score_threshold=self.confidence_threshold,
            batch_size=len(images),
            iou_threshold=self.nms_iou,
            max_detections=self.max_detections,
        )
        self._original_shapes = [image.shape for image in images]
        self.inputs += len(images)

    def _create_object_prediction_list_from_original_predictions(
        self, shift_amount_list=((0, 0),), full_shape_list=None
    ) -> None:
        shifts = fix_shift_amount_list(list(shift_amount_list) if shift_amount_list else None)
        shapes = fix_full_shape_list(full_shape_list) or [None] * len(self._original_predictions)
        self._object_prediction_list_per_image = [
            [
                ObjectPrediction(
                    bbox=box.tolist(),
                    category_id=0,
                    category_name=CATEGORY["0"],
                    score=float(score),
                    shift_amount=list(shift),
                    full_shape=shape,
                )
                for box, score in zip(boxes, scores, strict=True)
            ]
            for (boxes, scores), shift, shape in zip(self._original_predictions, shifts, shapes, strict=True)
        ]


def load_net(path: Path) -> RTMDet:
    saved = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("rtmdet", "state_dict"):
        if key not in saved:
            raise ValueError(f"{path}: no {key!r} entry (expected tools/sahi/bridge.py's detector file)")
    net = RTMDet(**saved["rtmdet"])
    net.load_state_dict(saved["state_dict"])
    return net.eval()


def sliced(model: SynLocDetectionModel, image: np.ndarray, settings: dict, batch_size: int):
    return get_sliced_prediction(
        image,
        model,
        slice_height=settings["slice_size"],
        slice_width=settings["slice_size"],
        overlap_height_ratio=settings["overlap"],
        overlap_width_ratio=settings["overlap"],
        perform_standard_pred=settings["perform_standard_pred"],
        postprocess_type=settings["postprocess_type"],
        postprocess_match_metric=settings["postprocess_match_metric"],
        postprocess_match_threshold=settings["postprocess_match_threshold"],
        postprocess_class_agnostic=settings["postprocess_class_agnostic"],
        verbose=0,
        auto_slice_resolution=False,
        batch_size=batch_size,
        # The merge asked for is the arm's (SAHI would replace a GREEDYNMM by NMS/IOU below a 0.1 threshold).
        force_postprocess_type=True,
    )


def predict(job: Path) -> None:
    settings = json.loads((job / "settings.json").read_text())
    torch.set_num_threads(int(settings["threads"]))
    torch.set_flush_denormal(bool(settings["flush_denormal"]))
    with np.load(job / "frames.npz") as data:
        warmup = data["warmup"]
        frames = [data[f"frame_{i}"] for i in range(int(settings["frames"]))]
    model = SynLocDetectionModel(
        load_net(job / "detector.pt"),
        input_size=int(settings["input_size"]),
        nms_iou=float(settings["nms_iou"]),
        max_detections=int(settings["max_detections"]),
        confidence_threshold=float(settings["score_threshold"]),
    )
    results, runs = {}, []
    with torch.inference_mode():
        for batch_size in settings["batch_sizes"]:
            sliced(model, warmup, settings, batch_size)
            rounds = []
            for _ in range(int(settings["rounds"])):
                model.inputs = 0
                start = time.perf_counter()
                found = [sliced(model, frame, settings, batch_size).object_prediction_list for frame in frames]
                rounds.append(time.perf_counter() - start)
            runs.append(
                {"batch_size": batch_size, "seconds": min(rounds), "inputs_per_frame": model.inputs / len(frames)}
            )
            for i, predictions in enumerate(found):
                results[f"b{batch_size}_f{i}_boxes"] = np.array(
                    [p.bbox.to_xyxy() for p in predictions], dtype=np.float64
                ).reshape(-1, 4)
                results[f"b{batch_size}_f{i}_scores"] = np.array([p.score.value for p in predictions], dtype=np.float64)
    slices = {}
    for i, frame in enumerate(frames):
        cut = slice_image(
            frame,
            slice_height=settings["slice_size"],
            slice_width=settings["slice_size"],
            overlap_height_ratio=settings["overlap"],
            overlap_width_ratio=settings["overlap"],
            auto_slice_resolution=False,
        )
        slices[f"f{i}"] = np.array(
            [
                [x, y, x + im.shape[1], y + im.shape[0]]
                for (x, y), im in zip(cut.starting_pixels, cut.images, strict=True)
            ],
            dtype=np.int64,
        ).reshape(-1, 4)
    np.savez(job / "sahi_results.npz", **results)
    np.savez(job / "sahi_slices.npz", **slices)
    report = {"sahi_version": sahi.__version__, "postprocess_backend": resolve_backend(), "runs": runs}
    (job / "sahi_run.json").write_text(json.dumps(report, indent=1))


def _pair(value) -> tuple:
    """``v`` or ``[w, h]`` -> ``(w, h)``."""
    return tuple(value) if isinstance(value, list) else (value, value)


def grid(sizes_file: Path, out: Path) -> None:
    windows = []
    for case in json.loads(sizes_file.read_text()):
        (slice_w, slice_h), (ratio_w, ratio_h) = _pair(case["slice_size"]), _pair(case["overlap"])
        windows.append(
            get_slice_bboxes(
                image_height=case["height"],
                image_width=case["width"],
                slice_height=slice_h,
                slice_width=slice_w,
                auto_slice_resolution=False,
                overlap_height_ratio=ratio_h,
                overlap_width_ratio=ratio_w,
            )
        )
    out.write_text(json.dumps([[[int(v) for v in w] for w in ws] for ws in windows]))


def main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[0] == "predict":
        predict(Path(argv[1]))
    elif len(argv) == 3 and argv[0] == "grid":
        grid(Path(argv[1]), Path(argv[2]))
    else:
        print(__doc__, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
