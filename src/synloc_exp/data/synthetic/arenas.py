"""The arenas of the synthetic benchmark: one static camera, one wide-angle lens and one look per arena.

As in SynLoc, an arena is a stadium seen by a fixed camera behind one touchline near the halfway line,
covering half of the pitch. Its lens is a ``lens.json``-style polynomial from the family of the real
example's lens, turned into ``dist_poly``/``undist_poly`` by :func:`synloc_exp.geometry.camera_from_lens`
exactly as the devkit's ``make_camera`` does. Because pixels are normalized by the width, one arena
camera serves every resolution.

World frame (metres, z up): the pitch is centred on the origin with its length along y and its width
along x; the camera stands on the x < 0 side and looks towards +x, at the half ``y * half_sign < 0``.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from synloc_exp.geometry import camera_from_lens, project_to_image, ray_cast_to_ground

# The lens of the real example scene (sskit's example/lens.json): degrees from sensor millimetres,
# negated, lowest power first.
EXAMPLE_LENS = {
    "dewarped_focal": 1,
    "dist_poly": [
        -0.044636843695927075,
        -2.3318445118889244,
        -0.009093617311161777,
        0.00046133422394861,
        -3.242801627556576e-05,
    ],
    "sensor_width": 36.0,
    "pixel_width": 1,
}

NUM_ARENAS = 17
# Camera placement, as broadcast installations stand (the real example: 8.8 m high, 11.8 m behind the near
# touchline). Heights by the arena's index, so that every held-out split of the default arena sets (val 11-12,
# test 13-14, challenge 15-16) has a camera below 12 m and the test split a low one that sees the near field
# (7-12 m): index % 6 == 5 a high camera (14-22 m), index % 6 == 1 a low one (5-6 m), the others 6-12 m
# (a triangular law peaking at 8 m, median 8.5 m).
HIGH_CAMERA_HEIGHT = (14.0, 22.0)
LOW_CAMERA_HEIGHT = (5.0, 6.0)
CAMERA_HEIGHT = (6.0, 8.0, 12.0)  # (low, mode, high) of the triangular law
CAMERA_CYCLE = 6
CAMERA_BACK = (3.0, 15.0)  # metres behind the near touchline
ARENA_TAG = 0x5A7E0A  # separates the arenas' random streams from the frames' ones

# FIFA pitch markings (metres).
LINE_WIDTH = 0.12
CENTRE_CIRCLE = 9.15
PENALTY_DEPTH, PENALTY_HALF_WIDTH = 16.5, 20.16
GOAL_AREA_DEPTH, GOAL_AREA_HALF_WIDTH = 5.5, 9.16
PENALTY_SPOT = 11.0
GOAL_HALF_WIDTH, GOAL_HEIGHT, GOAL_DEPTH = 3.66, 2.44, 2.0

GRASS = np.array(
    [[70, 122, 48], [58, 110, 44], [84, 130, 56], [64, 118, 62], [92, 128, 50], [52, 100, 40]], dtype=np.float64
)
AD_COLOURS = np.array(
    [
        [20, 40, 120], [200, 30, 30], [240, 240, 240], [20, 20, 25], [240, 200, 20], [30, 120, 60],
        [0, 150, 200], [230, 110, 20], [120, 20, 90], [60, 60, 70],
    ],
    dtype=np.float64,
)  # fmt: skip
CROWD_COLOURS = np.array(
    [
        [30, 40, 90], [200, 40, 40], [220, 220, 220], [25, 25, 30], [230, 200, 40], [60, 90, 60],
        [120, 80, 60], [90, 90, 100], [180, 160, 140], [40, 90, 160], [150, 40, 50], [70, 60, 50],
    ],
    dtype=np.float64,
)  # fmt: skip
SKIN_TONES = np.array([[224, 182, 150], [198, 146, 110], [160, 110, 80], [110, 72, 50], [236, 196, 170]], np.float64)


@dataclass(eq=False)
class Arena:
    """One stadium and its camera. ``look`` holds the colours and the sizes of what surrounds the pitch."""

    index: int
    camera_matrix: np.ndarray  # (3, 4) [R | t] with det(R) = -1, as the release's
    dist_poly: np.ndarray  # (9,)
    undist_poly: np.ndarray  # (9,)
    lens: dict[str, Any]
    pitch_length: float
    pitch_width: float
    half_sign: float  # the camera sees the half with y * half_sign <= 0
    camera_height: float
    camera_back: float  # distance behind the near touchline
    look: dict[str, Any] = field(default_factory=dict)
    key: str = ""

    @property
    def camera_position(self) -> np.ndarray:
        rotation, t = self.camera_matrix[:, :3], self.camera_matrix[:, 3]
        return -np.linalg.solve(rotation, t)


def seed_sequence(seed: int, *words: int | str) -> np.random.SeedSequence:
    """A stream keyed by the dataset seed and a path of words (strings hashed with crc32)."""
    entropy = [int(seed)] + [zlib.crc32(w.encode()) if isinstance(w, str) else int(w) for w in words]
    return np.random.SeedSequence(entropy)


def sample_lens(rng: np.random.Generator) -> dict[str, Any]:
    """A ``lens.json`` from the family of the real example's: its angle(mm) curve stretched by a focal factor.

    ``angle'(mm) = angle(f * mm)``, so f > 1 widens the field of view; the higher-order terms are jittered
    by up to 15 % so that the arenas' distortions differ in shape, not only in scale.
    """
    base = np.asarray(EXAMPLE_LENS["dist_poly"], dtype=np.float64)
    focal = rng.uniform(0.82, 1.12)
    powers = np.arange(len(base))
    jitter = np.ones(len(base))
    jitter[2:] = rng.uniform(0.85, 1.15, len(base) - 2)
    coefficients = base * focal**powers * jitter
    return {**EXAMPLE_LENS, "dist_poly": coefficients.tolist()}


def look_at_camera(position, yaw: float, tilt: float, roll: float = 0.0) -> np.ndarray:
    """(3, 4) release-style camera at ``position`` looking along heading ``yaw``, ``tilt`` below the horizon.

    Built as an OpenCV camera (x right, y down, z forward) and multiplied by -1, which gives the release's
    Blender convention (det R = -1) and leaves every projection unchanged.
    """
    forward = np.array([np.cos(tilt) * np.cos(yaw), np.cos(tilt) * np.sin(yaw), -np.sin(tilt)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    right, down = np.cos(roll) * right + np.sin(roll) * down, -np.sin(roll) * right + np.cos(roll) * down
    rotation = np.stack([right, down, forward])
    position = np.asarray(position, dtype=np.float64)
    return -np.concatenate([rotation, -(rotation @ position)[:, None]], axis=1)


def _aim(position, lens_cam, half_sign: float, pitch_length: float, pitch_width: float, rng: np.random.Generator):
    """Yaw and tilt covering the seen half, or ``None`` when the lens cannot hold both touchlines.

    Horizontally: the halfway line near one side edge, the far corner if it fits. Headings are measured from
    +x; the viewer's left is +y, so the y < 0 half (half_sign = 1) puts the halfway line at the left edge.
    Vertically, as broadcast installations are aimed: the far touchline in the upper part of the frame and
    the near touchline in frame (above the bottom edge, in the centre column); a camera tilted down far
    enough to see the near touchline whose far touchline then leaves the frame is refused.
    """
    undist_poly = lens_cam[2]
    half_fov = np.polyval(undist_poly, 0.5)  # angle at the left/right image edge (radians)
    far_x = pitch_width / 2
    past = rng.uniform(0.0, 12.0)  # metres past the halfway line along the far touchline
    halfway = half_sign * np.arctan2(half_sign * past - position[1], far_x - position[0])
    corner = half_sign * np.arctan2(-half_sign * (pitch_length / 2 + 3.0) - position[1], far_x + 3.0 - position[0])
    # In the half_sign = 1 frame the left edge (yaw + half_fov) looks at `halfway`; when the right edge
    # (yaw - half_fov) then misses the far corner, turn half way towards it.
    yaw = halfway - half_fov
    if yaw - half_fov > corner:
        yaw = (yaw + corner + half_fov) / 2
    yaw *= half_sign
    # Touchline points of the centre column lie in the camera's vertical plane: their angle from the
    # optical axis is undist(|v|), with v normalized by the width (the frame's half height is 9 / 32).
    half_height = 9 / 32
    cosine = max(np.cos(yaw), 1e-3)
    far_depression = np.arctan2(position[2], (far_x - position[0]) / cosine)
    near_depression = np.arctan2(position[2], max(-far_x - position[0], 0.5) / cosine)
    tilt = far_depression + np.polyval(undist_poly, rng.uniform(0.17, 0.26))
    near_lowest = np.polyval(undist_poly, rng.uniform(0.6, 0.9) * half_height)  # below the axis
    tilt = max(tilt, near_depression - near_lowest)
    if tilt - far_depression > np.polyval(undist_poly, 0.95 * half_height):
        return None  # the far touchline would leave the top of the frame
    return yaw, tilt


def _fit_error(camera_matrix, dist_poly, undist_poly) -> float:
    """Largest ground round-trip error (m) of pitch points through the fitted pair of polynomials."""
    xs, ys = np.meshgrid(np.linspace(-36, 36, 13), np.linspace(-56, 56, 15))
    ground = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    pixels = project_to_image(camera_matrix, dist_poly, ground, 1000.0, 1000.0 * 9 / 16)
    inside = (pixels[:, 0] > -1) & (pixels[:, 0] < 1001) & (pixels[:, 1] > -1) & (pixels[:, 1] < 1000 * 9 / 16 + 1)
    xy, valid = ray_cast_to_ground(camera_matrix, undist_poly, pixels[inside], 1000.0, 1000.0 * 9 / 16)
    if not valid.all():
        return np.inf
    return float(np.abs(xy - ground[inside, :2]).max())


def _sample_look(rng: np.random.Generator) -> dict[str, Any]:
    grass = GRASS[rng.integers(len(GRASS))] * rng.uniform(0.85, 1.15) + rng.normal(0, 4, 3)
    surround = (
        grass * rng.uniform(0.7, 0.9)
        if rng.random() < 0.6
        else np.array([[150, 70, 60], [110, 110, 110], [70, 90, 140]][rng.integers(3)], float)
    )
    home = CROWD_COLOURS[rng.integers(len(CROWD_COLOURS))]
    shadow = rng.random() < 0.5
    return {
        "grass": np.clip(grass, 20, 200),
        "stripe_contrast": rng.uniform(0.04, 0.12),
        "stripe_count": int(rng.integers(16, 25)),
        "stripe_axis": int(rng.random() < 0.2),  # 0: bands of constant y (across the pitch), 1: along it
        "patch_amplitude": rng.uniform(0.02, 0.07),
        "patch_waves": rng.uniform(-1, 1, (4, 2)) * rng.uniform(0.15, 0.8, (4, 1)),
        "patch_phase": rng.uniform(0, 2 * np.pi, 4),
        "line_colour": rng.uniform(215, 245) * np.array([1.0, 1.0, rng.uniform(0.96, 1.0)]),
        "line_wear": rng.uniform(0.8, 1.0),
        "runoff": rng.uniform(2.0, 5.0),
        "surround": surround,
        "board_distance": rng.uniform(3.0, 7.0),
        "board_end_distance": rng.uniform(3.0, 8.0),
        "board_height": rng.uniform(0.8, 1.0),
        "panel_length": rng.uniform(4.0, 10.0),
        "ad_palette": AD_COLOURS[rng.choice(len(AD_COLOURS), 5, replace=False)],
        "stand_gap": rng.uniform(0.5, 3.0),
        "stand_slope": np.radians(rng.uniform(25.0, 38.0)),
        "stand_top": rng.uniform(5.0, 15.0),
        "end_stand": rng.random() < 0.8,
        "roof": rng.random() < 0.6,
        "roof_gap": rng.uniform(2.5, 5.0),
        "seat_colour": CROWD_COLOURS[rng.integers(len(CROWD_COLOURS))] * rng.uniform(0.5, 0.9),
        "occupancy": rng.uniform(0.3, 0.95),
        "crowd_home": home,
        "crowd_home_share": rng.uniform(0.2, 0.6),
        "sky_horizon": rng.uniform(170, 235, 3) * np.array([1.0, 1.0, 1.05]),
        "sky_zenith": np.array([rng.uniform(80, 170), rng.uniform(120, 190), rng.uniform(180, 235)]),
        "skyline_heights": rng.uniform(0.0, np.radians(7.0), 64) * (rng.random(64) < 0.7),
        "skyline_colour": rng.uniform(40, 110, 3),
        "brightness": rng.uniform(0.85, 1.1),
        "tint": rng.uniform(0.95, 1.05, 3),
        "shadow": shadow,
        "shadow_direction": rng.uniform(0, 2 * np.pi),
        "shadow_offset": rng.uniform(-25.0, 25.0),
        "shadow_strength": rng.uniform(0.55, 0.8) if shadow else 1.0,
        "vignette": rng.uniform(0.0, 0.25),
        "texture_seed": int(rng.integers(2**31)),
    }


def make_arena(seed: int, index: int) -> Arena:
    """Arena ``index`` of the benchmark generated with ``seed`` (independent of how many arenas there are)."""
    rng = np.random.default_rng(seed_sequence(seed, ARENA_TAG, index))
    pitch_length, pitch_width = rng.uniform(100.0, 110.0), rng.uniform(64.0, 72.0)
    half_sign = float(rng.choice([-1.0, 1.0]))
    for _ in range(200):
        lens = sample_lens(rng)
        slot = index % CAMERA_CYCLE
        if slot == 1:
            height = rng.uniform(*LOW_CAMERA_HEIGHT)
        elif slot == CAMERA_CYCLE - 1:
            height = rng.uniform(*HIGH_CAMERA_HEIGHT)
        else:
            height = rng.triangular(*CAMERA_HEIGHT)
        back = rng.uniform(*CAMERA_BACK)
        position = np.array([-(pitch_width / 2 + back), half_sign * rng.uniform(-6.0, 6.0), height])
        lens_cam = camera_from_lens(np.eye(4), lens)
        aim = _aim(position, lens_cam, half_sign, pitch_length, pitch_width, rng)
        if aim is None:
            continue
        camera = look_at_camera(position, *aim, np.radians(rng.normal(0.0, 0.8)))
        _, dist_poly, undist_poly = camera_from_lens(camera, lens)
        if _fit_error(camera, dist_poly, undist_poly) < 2e-3:
            break
    else:  # pragma: no cover - tried for every arena of seeds 0-99
        raise RuntimeError(f"arena {index}: no camera of the family saw both touchlines with a consistent lens fit")
    arena = Arena(
        index=index,
        camera_matrix=camera,
        dist_poly=dist_poly,
        undist_poly=undist_poly,
        lens=lens,
        pitch_length=pitch_length,
        pitch_width=pitch_width,
        half_sign=half_sign,
        camera_height=float(height),
        camera_back=float(back),
        look=_sample_look(rng),
    )
    arena.key = f"{seed}:{index}"
    return arena


def check_arena_splits(arena_splits: dict[str, list[int]], num_arenas: int) -> None:
    """The splits' arenas must be valid indices, non-empty and pairwise disjoint (held out, as in SynLoc)."""
    owner: dict[int, str] = {}
    for split, indices in arena_splits.items():
        if not indices:
            raise ValueError(f"data.arena_splits.{split}: expected at least one arena index")
        for index in indices:
            if not 0 <= int(index) < num_arenas:
                raise ValueError(f"data.arena_splits.{split}: arena {index} is not in [0, {num_arenas})")
            if int(index) in owner and owner[int(index)] != split:
                raise ValueError(
                    f"data.arena_splits: arena {index} is in both {owner[int(index)]!r} and {split!r}; "
                    "the splits must use disjoint arenas"
                )
            owner[int(index)] = split


def pitch_lines(length: float, width: float):
    """The markings as (segments (S, 2, 2), circles (C, 3) centre + radius, arcs (A, 3) with their ends).

    Arcs are circles of which only a part is painted: the penalty arcs (outside the penalty areas) and the
    corner arcs (inside the pitch); ``arc_kind`` tells them apart: 0 penalty arc, 1 corner arc.
    """
    hl, hw = length / 2, width / 2
    segments = [
        [[-hw, -hl], [-hw, hl]],
        [[hw, -hl], [hw, hl]],
        [[-hw, -hl], [hw, -hl]],
        [[-hw, hl], [hw, hl]],
        [[-hw, 0.0], [hw, 0.0]],
    ]
    arcs = []
    for end in (-1.0, 1.0):
        goal_line = end * hl
        for depth, half in ((PENALTY_DEPTH, PENALTY_HALF_WIDTH), (GOAL_AREA_DEPTH, GOAL_AREA_HALF_WIDTH)):
            inner = goal_line - end * depth
            segments += [
                [[-half, goal_line], [-half, inner]],
                [[half, goal_line], [half, inner]],
                [[-half, inner], [half, inner]],
            ]
        arcs.append([0.0, goal_line - end * PENALTY_SPOT, CENTRE_CIRCLE, 0])
        for side in (-1.0, 1.0):
            arcs.append([side * hw, goal_line, 1.0, 1])
    circles = [[0.0, 0.0, CENTRE_CIRCLE]]
    spots = [[0.0, 0.0], [0.0, -hl + PENALTY_SPOT], [0.0, hl - PENALTY_SPOT]]
    return (
        np.asarray(segments, dtype=np.float64),
        np.asarray(circles, dtype=np.float64),
        np.asarray(arcs, dtype=np.float64),
        np.asarray(spots, dtype=np.float64),
    )


def texture_hash(a: np.ndarray, b: np.ndarray, seed: int) -> np.ndarray:
    """A cheap integer hash of two integer grids (uint32), for per-cell colours of boards and crowds."""
    h = a.astype(np.int64).astype(np.uint32) * np.uint32(0x9E3779B1)
    h ^= b.astype(np.int64).astype(np.uint32) * np.uint32(0x85EBCA77)
    h ^= np.uint32(seed & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return h
