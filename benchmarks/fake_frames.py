"""A small SynLoc-format split of procedural frames for the throughput benchmarks: person-sized coloured
rectangles with valid annotations (box, both keypoints, a dummy camera). Not a benchmark file itself."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from synloc_exp.data import write_annotations


def write_fake_split(
    root: Path,
    width: int,
    height: int,
    num_frames: int,
    people: int,
    person_height: tuple[float, float],
    rng: np.random.Generator,
    noise_background: bool = False,
) -> list[np.ndarray]:
    """Write ``root/train`` and ``root/annotations/train.json``; returns each frame's boxes (N, 4) xyxy.

    People are ``person_height`` (min, max) pixels tall and 0.4 as wide, on a green or random-noise frame.
    """
    (root / "train").mkdir(parents=True, exist_ok=True)
    camera = np.concatenate([np.eye(3), [[0.0], [0.0], [10.0]]], axis=1)
    poly = [0.0] * 7 + [1.0, 0.0]
    images, annotations, boxes = [], [], []
    for f in range(num_frames):
        if noise_background:
            frame = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
        else:
            frame = np.full((height, width, 3), (40, 140, 50), np.uint8)
        frame_boxes = []
        for _ in range(people):
            h = float(rng.uniform(*person_height))
            w = max(2.0, h * 0.4)
            x, y = float(rng.uniform(0, width - w)), float(rng.uniform(0, height - h))
            colour = tuple(int(c) for c in rng.integers(0, 255, 3))
            cv2.rectangle(frame, (int(x), int(y)), (int(x + w), int(y + h)), colour, -1)
            frame_boxes.append([x, y, x + w, y + h])
            annotations.append(
                {
                    "id": len(annotations) + 1,
                    "image_id": f + 1,
                    "category_id": 1,
                    "bbox": [x, y, w, h],
                    "keypoints": [x + w / 2, y + h / 2, 2, x + w / 2, y + h, 2],
                    "position_on_pitch": [0.0, 0.0],
                }
            )
        name = f"{f + 1:06d}.jpg"
        cv2.imwrite(str(root / "train" / name), frame)
        images.append(
            {
                "id": f + 1,
                "file_name": name,
                "width": width,
                "height": height,
                "camera_matrix": camera.tolist(),
                "dist_poly": poly,
                "undist_poly": poly,
            }
        )
        boxes.append(np.array(frame_boxes))
    write_annotations(root / "annotations" / "train.json", {"images": images, "annotations": annotations})
    return boxes
