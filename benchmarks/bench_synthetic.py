"""Synthetic benchmark generation speed: frames per second per core at demo (960x540) and 4K size."""

from __future__ import annotations

import tempfile
import time

import numpy as np

from synloc_exp.data.synthetic import SceneSettings, encode_jpeg, frame_seed, generate, render_frame
from synloc_exp.data.synthetic.arenas import make_arena

DEMO = (960, 540)
UHD = (3840, 2160)


def frames_per_second(width: int, height: int, frames: int, settings: SceneSettings) -> tuple[float, float]:
    """(seconds of the first frame, which ray-traces the arena background; steady frames/s, render + JPEG)."""
    arena = make_arena(0, 0)
    start = time.perf_counter()
    render_frame(arena, width, height, np.random.default_rng(0), settings)
    first = time.perf_counter() - start
    start = time.perf_counter()
    for index in range(frames):
        image, _ = render_frame(arena, width, height, np.random.default_rng(frame_seed(0, "bench", index)), settings)
        encode_jpeg(image, settings.jpeg_quality)
    return first, frames / (time.perf_counter() - start)


def run(report) -> None:
    # Paper size draws people at 1x with anti-aliased polygons (a 2x canvas would be 7680x4320).
    for name, size, frames, settings in (
        ("demo 960x540", DEMO, 30, SceneSettings(supersample=2)),
        ("4K 3840x2160", UHD, 4, SceneSettings(supersample=1)),
    ):
        first, fps = frames_per_second(*size, frames, settings)
        report(f"synthetic {name} frames/s per core (render + JPEG)", fps, "frames/s")
        report(f"synthetic {name} arena background ray trace (once per arena and process)", first, "s")
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        generate(folder, "val", 24, *DEMO, seed=0, workers=1, progress=False)
        report(
            "synthetic generate() demo end to end, 1 process (2 arenas traced, files written)",
            24 / (time.perf_counter() - start),
            "frames/s",
        )
