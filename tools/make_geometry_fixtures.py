"""Generate golden camera-model values from the SynLoc devkit (``sskit``) for tests/test_geometry.py.

sskit is a project dependency, so this runs in the project's environment:

    .venv/bin/python tools/make_geometry_fixtures.py

It writes tests/fixtures/geometry/devkit_cases.json: for random look-at cameras (half with Blender's
det(R) = -1, half OpenCV-style det(R) = +1) and lenses scaled from the example scene's ``lens.json``,
the devkit's ``make_camera`` calibration, ``world_to_image`` of random world points (in pixels) and
``image_to_ground`` of random pixels, with whether each ground hit lies in front of the camera. The devkit
runs in float64 (its default dtype is float32). The geometry here is written independently of
``synloc_exp.geometry`` so the fixture does not check the code against itself.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import sskit
import torch

# lens.json of the devkit's example scene (data only; no synloc_exp code is used to make the fixture).
from synloc_exp.data.synthetic.arenas import EXAMPLE_LENS

OUT = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "geometry" / "devkit_cases.json"
SIZES = [(3840, 2160), (1920, 1080), (960, 540)]
CASES = 8
POINTS = 24


def look_at(position, target, roll, handedness):
    forward = target - position
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    rotation = np.stack([right, down, forward])
    camera = np.eye(4)
    camera[:3] = handedness * np.hstack([rotation, (-rotation @ position)[:, None]])
    return camera


def case(rng: np.random.Generator, index: int) -> dict:
    handedness = -1 if index % 2 == 0 else 1
    position = np.array([rng.uniform(-50, 50), rng.uniform(-75, -45), rng.uniform(4, 35)])
    target = np.array([rng.uniform(-25, 25), rng.uniform(-15, 25), 0.0])
    camera4 = look_at(position, target, rng.uniform(-0.15, 0.15), handedness)
    scale = rng.uniform(0.85, 1.2)
    lens = {**EXAMPLE_LENS, "dist_poly": [c * scale for c in EXAMPLE_LENS["dist_poly"]]}
    width, height = SIZES[index % len(SIZES)]
    matrix, dist_poly, undist_poly = sskit.make_camera(camera4, lens)

    # World points near the target, up to 2 m high, within 0.55 rad of the optical axis (inside the lens).
    world = target + rng.uniform([-20, -20, 0], [20, 20, 2], (4 * POINTS, 3))
    cam = world @ camera4[:3, :3].T + camera4[:3, 3]
    depth = handedness * cam[:, 2]
    axis_angle = np.arccos(np.clip(depth / np.linalg.norm(cam, axis=1), -1, 1))
    world = world[(depth > 0) & (axis_angle < 0.55)][:POINTS]
    normalized = sskit.world_to_image(matrix, dist_poly, torch.tensor(world))
    pixels = sskit.unnormalize(normalized, (3, height, width)).numpy()

    # Random pixels over the frame, some above the horizon; the devkit returns a point for every one.
    query = rng.uniform([0, 0], [width - 1, height - 1], (POINTS, 2))
    ground = sskit.image_to_ground(matrix, undist_poly, sskit.normalize(torch.tensor(query), (3, height, width)))
    ground = ground.numpy()
    hit_cam = np.hstack([ground, np.ones((len(ground), 1))]) @ camera4[:3].T
    angle = np.polyval(
        undist_poly.numpy(), np.linalg.norm(sskit.normalize(torch.tensor(query), (3, height, width)).numpy(), axis=1)
    )
    in_front = (handedness * hit_cam[:, 2] > 0) & (angle < np.pi / 2)
    return {
        "camera4": camera4.tolist(),
        "lens": lens,
        "width": width,
        "height": height,
        "handedness": handedness,
        "camera_matrix": matrix.tolist(),
        "dist_poly": dist_poly.tolist(),
        "undist_poly": undist_poly.tolist(),
        "world": world.tolist(),
        "pixels": pixels.tolist(),
        "query_pixels": query.tolist(),
        "ground_xy": ground[:, :2].tolist(),
        "in_front": in_front.tolist(),
    }


def main() -> None:
    torch.set_default_dtype(torch.float64)
    rng = np.random.default_rng(20240613)
    cases = [case(rng, i) for i in range(CASES)]
    OUT.parent.mkdir(parents=True, exist_ok=True)
    payload = {"generator": "tools/make_geometry_fixtures.py", "sskit": sskit.__version__, "cases": cases}
    OUT.write_text(json.dumps(payload, indent=1) + "\n")
    print(f"wrote {OUT} ({len(cases)} cameras)")


if __name__ == "__main__":
    main()
