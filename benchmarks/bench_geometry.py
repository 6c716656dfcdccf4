"""Ray casting throughput (1e6 points) against the devkit's ``image_to_ground``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from synloc_exp.geometry import camera_from_lens, normalize_pixels, ray_cast_to_ground

N = 1_000_000
EXAMPLE = Path(__file__).resolve().parents[2] / "shared" / "synloc-example"


def camera():
    if (EXAMPLE / "lens.json").is_file():
        return camera_from_lens(np.load(EXAMPLE / "camera_matrix.npy"), json.loads((EXAMPLE / "lens.json").read_text()))
    from synloc_exp.data.synthetic.arenas import make_arena  # pragma: no cover - without ../shared

    arena = make_arena(0, 0)
    return arena.camera_matrix, arena.dist_poly, arena.undist_poly


def best_of(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def run(report) -> None:
    matrix, _, undist = camera()
    width, height = 3840, 2160
    pixels = np.random.default_rng(0).uniform((0, height * 0.3), (width, height), (N, 2))
    ours = best_of(lambda: ray_cast_to_ground(matrix, undist, pixels, width, height))
    report("ray_cast_to_ground points/s (1e6 points, float64)", N / ours, "pts/s")
    try:
        import sskit
        import torch
    except ImportError:
        return
    cam_t, undist_t = torch.tensor(matrix), torch.tensor(undist)
    normalized = torch.from_numpy(normalize_pixels(pixels, width, height))
    pixels_t = torch.from_numpy(pixels)

    def devkit_from_pixels():
        sskit.image_to_ground(cam_t, undist_t, sskit.normalize(pixels_t, (3, height, width)))

    # Ours starts from pixels and also flags the rays that miss the pitch; the devkit's image_to_ground
    # starts from normalized coordinates, so it is timed both alone and with its own sskit.normalize.
    alone = best_of(lambda: sskit.image_to_ground(cam_t, undist_t, normalized))
    from_pixels = best_of(devkit_from_pixels)
    report("sskit.image_to_ground points/s (same points, normalized, float64)", N / alone, "pts/s")
    report("sskit.normalize + image_to_ground points/s (same pixels, float64)", N / from_pixels, "pts/s")
    report("speed-up ours / devkit, from pixels (target >= 1)", from_pixels / ours, "x")
    report("speed-up ours / devkit image_to_ground alone", alone / ours, "x")
