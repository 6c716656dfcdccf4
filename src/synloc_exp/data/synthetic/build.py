"""The embedded default benchmark: procedural SynLoc frames in the exact released format.

``generate`` writes ``<root>/<split>/NNNNNN.jpg`` and ``<root>/annotations/<split>.json`` with every field of
the release. Each frame is an arena (a held-out set per split, as in SynLoc) with 6-24 articulated people
(two teams, goalkeepers, referees, bystanders) placed on and around its pitch and rendered through the
arena's real camera model, back to front. ``bbox`` and ``area`` come from each person's visible pixels; the
pelvis is a joint of the figure and ``pelvis_ground`` its vertical projection onto z = 0.

Every frame is a pure function of ``(seed, split, index)`` and the settings, so the output is
byte-identical whatever the number of worker processes. ``ensure_dataset`` generates the default dataset
once per settings (under a file lock, a manifest written last) and reuses it afterwards, in the release's
published form when ``data.release`` asks for it (:mod:`~synloc_exp.data.synthetic.release`).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from filelock import FileLock
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from synloc_exp.data.format import CATEGORIES, annotation_path, image_dir, write_annotations
from synloc_exp.data.synthetic.arenas import (
    GOAL_DEPTH,
    GOAL_HALF_WIDTH,
    GOAL_HEIGHT,
    NUM_ARENAS,
    SKIN_TONES,
    Arena,
    check_arena_splits,
    make_arena,
    seed_sequence,
)
from synloc_exp.data.synthetic.release import (
    CHALLENGE,
    MINI,
    ReleaseSettings,
    archive_dir,
    pack_release,
    private_annotation_path,
    publish_challenge,
    release_settings,
    split_files,
    write_mini,
)
from synloc_exp.data.synthetic.render import (
    CAPSULE_A,
    CAPSULE_B,
    CAPSULE_PART,
    CAPSULE_RADIUS,
    NUM_PARTS,
    POSE_FIELDS,
    Drawable,
    draw_ground_shadows,
    figure_joints,
    place_figures,
    rasterize,
    render_background,
)
from synloc_exp.geometry import project_to_image
from synloc_exp.io import atomic_write, config_hash, read_json, write_json

log = logging.getLogger(__name__)

GENERATOR_VERSION = 3  # part of the dataset key: bump when the rendering changes
SPLITS = ("train", "val", "test", "challenge")
DEFAULT_ARENA_SPLITS = {
    "train": list(range(0, 11)),
    "val": [11, 12],
    "test": [13, 14],
    "challenge": [15, 16],
}
# Keys of the `data` config node that do not change the generated files.
# Settings that do not change the generated files: where they go, which splits, processes, how they are read.
NON_GENERATION_KEYS = ("name", "root", "splits", "workers", "scale", "images_root")
MANIFEST = "synthetic.json"
FRAMES_PER_PROCESS = 8

PLAYER, GOALKEEPER, REFEREE, BYSTANDER = "Player", "Goalkeeper", "Referee", "Bystander"
KIT_COLOURS = np.array(
    [
        [200, 30, 35], [30, 60, 170], [235, 235, 235], [240, 210, 30], [25, 25, 30], [20, 120, 60],
        [240, 120, 20], [110, 170, 230], [100, 40, 140], [20, 30, 80], [120, 20, 40], [230, 120, 170],
    ],
    dtype=np.float64,
)  # fmt: skip
BRIGHT_COLOURS = np.array(
    [[170, 230, 40], [250, 140, 20], [240, 90, 170], [40, 210, 220], [150, 150, 150], [250, 240, 60]], np.float64
)
HAIR_COLOURS = np.array([[25, 20, 18], [60, 40, 25], [110, 75, 40], [200, 170, 110], [140, 140, 140]], np.float64)
POSE_WEIGHTS = {
    PLAYER: {"running": 0.22, "walking": 0.34, "standing": 0.3, "leaning": 0.09, "crouching": 0.05},
    GOALKEEPER: {"keeper": 0.6, "standing": 0.25, "walking": 0.15},
    REFEREE: {"running": 0.3, "walking": 0.35, "standing": 0.35},
    BYSTANDER: {"standing": 0.55, "arms_folded": 0.3, "walking": 0.1, "crouching": 0.05},
}


@dataclass(frozen=True)
class SceneSettings:
    """What a frame holds and how it is finished (everything but the size, the seed and the arenas)."""

    people: tuple[int, int] = (6, 24)  # people per frame, all roles, inclusive
    bystanders: tuple[int, int] = (0, 3)  # behind the far touchline and the goal line
    near_side: tuple[int, int] = (0, 2)  # substitutes and staff by the near touchline (the technical area)
    near_side_prob: float = 0.5  # chance that a frame has anyone there
    near_third: float = 0.07  # share of the players in the third of the pitch nearest the camera
    cluster_prob: float = 0.45  # chance of a tight cluster (a duel, a set piece) in a frame
    supersample: int = 2  # people are drawn at this multiple of the frame size, then area-downsampled
    jpeg_quality: int = 90
    noise: tuple[float, float] = (1.0, 3.5)  # sensor noise sigma (grey levels), drawn per frame
    min_visible_area: float = 1.0  # output pixels a person must show to be annotated

    def __post_init__(self):
        lo, hi = self.people
        if not 1 <= lo <= hi <= 250:
            raise ValueError(f"people: expected 1 <= min <= max <= 250, got {self.people}")
        for name in ("bystanders", "near_side"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name}: expected 0 <= min <= max, got {getattr(self, name)}")
        for name in ("near_side_prob", "near_third", "cluster_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: expected a probability in [0, 1], got {getattr(self, name)}")
        if self.supersample < 1:
            raise ValueError(f"supersample: expected an integer >= 1, got {self.supersample}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality: expected 1..100, got {self.jpeg_quality}")


# ----------------------------------------------------------------------------------------------------------
# One frame.


@dataclass
class _Cache:
    """Per-process memo of what depends only on the arena and the frame size (backgrounds, walkable ground)."""

    backgrounds: dict[tuple, np.ndarray] = field(default_factory=dict)
    grounds: dict[tuple, dict[str, np.ndarray]] = field(default_factory=dict)
    max_bytes: int = 768 << 20

    def background(self, arena: Arena, width: int, height: int, supersample: int) -> np.ndarray:
        key = (arena.key, width, height, supersample)
        if key not in self.backgrounds:
            image = render_background(arena, width, height)
            if supersample > 1:
                size = (width * supersample, height * supersample)
                image = cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)
            while self.backgrounds and sum(b.nbytes for b in self.backgrounds.values()) + image.nbytes > self.max_bytes:
                self.backgrounds.pop(next(iter(self.backgrounds)))
            self.backgrounds[key] = image
        return self.backgrounds[key]

    def ground(self, arena: Arena, width: int, height: int) -> dict[str, np.ndarray]:
        key = (arena.key, width, height)
        if key not in self.grounds:
            self.grounds[key] = _walkable_ground(arena, width, height)
        return self.grounds[key]


_CACHE = _Cache()


def _walkable_ground(arena: Arena, width: int, height: int, step: float = 0.5) -> dict[str, np.ndarray]:
    """Ground points (0.5 m grid) in the frame, by region (pitch, its near third, touchlines, near side...).

    A person stands where the ground point is in the frame; the body may leave it (cut by the frame's edge),
    as the release keeps them: the devkit's ``make_coco.py`` annotates every human of a scene, with no test
    of the frame or of visibility. Only people whose ground point leaves the frame are not placed, since no
    keypoint in the image can localize them.
    """
    look = arena.look
    hl, hw = arena.pitch_length / 2, arena.pitch_width / 2
    xs = np.arange(-hw - 14.0, hw + look["board_distance"] - 0.5, step)
    ys = np.arange(-hl - look["board_end_distance"] + 0.5, hl + look["board_end_distance"] - 0.5, step)
    gx, gy = np.meshgrid(xs, ys)
    feet = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    ok = np.ones(len(feet), bool)
    camera = arena.camera_matrix
    centre = arena.camera_position
    # Too close to the camera (or behind it) cannot be a visible standing person.
    ok &= np.hypot(feet[:, 0] - centre[0], feet[:, 1] - centre[1]) > 3.0
    rotation_z = np.sign(np.linalg.det(camera[:, :3])) * (feet @ camera[2, :3] + camera[2, 3])
    ok &= rotation_z > 1.0
    uv = np.full((len(feet), 2), -1e9)
    uv[ok] = project_to_image(camera, arena.dist_poly, feet[ok], width, height)
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= height - 1)
    xy = feet[ok, :2]
    ax, ay = np.abs(xy[:, 0]), np.abs(xy[:, 1])
    on_pitch = (ax <= hw) & (ay <= hl)
    near = xy[:, 0] < -hw  # beyond the near touchline, on the camera's side
    return {
        "pitch": xy[on_pitch & (xy[:, 0] >= -hw / 3)],
        "near_third": xy[on_pitch & (xy[:, 0] < -hw / 3)],
        "touchline": xy[(xy[:, 0] > hw + 0.3) & (xy[:, 0] < hw + 2.0) & (ay < hl)],
        "near_touchline": xy[near & (ax > hw + 0.3) & (ax < hw + 2.0) & (ay < hl)],
        # The technical area and the warm-up strip: between the near touchline and the camera's stand,
        # along the halfway line.
        "near_side": xy[near & (ax > hw + 1.0) & (ax < hw + 6.0) & (ay < 25.0)],
        # Behind the far touchline and the goal line (the near side has its own people).
        "outside": xy[~on_pitch & ~near & ((ax > hw + 1.0) | (ay > hl + 1.0))],
        "box": xy[on_pitch & (ay > hl - 16.5) & (xy[:, 1] * arena.half_sign < 0) & (ax < 20.0)],
    }


def _pick(rng: np.random.Generator, points: np.ndarray, count: int) -> np.ndarray:
    if not len(points) or count <= 0:
        return np.zeros((0, 2))
    return points[rng.integers(len(points), size=count)] + rng.uniform(-0.25, 0.25, (count, 2))


def _separate(candidates: np.ndarray, taken: list[np.ndarray], count: int, min_distance: float) -> list[np.ndarray]:
    out = []
    for point in candidates:
        if len(out) == count:
            break
        others = taken + out
        if not others or np.min(np.linalg.norm(np.asarray(others) - point, axis=1)) >= min_distance:
            out.append(point)
    return out


def _distinct_colours(rng: np.random.Generator, palette: np.ndarray, avoid: list[np.ndarray], count: int):
    """``count`` colours of ``palette``, each far (in RGB) from those in ``avoid`` and from each other."""
    chosen: list[np.ndarray] = []
    for index in rng.permutation(len(palette)):
        colour = palette[index]
        if all(np.linalg.norm(colour - other) > 120 for other in avoid + chosen):
            chosen.append(colour)
        if len(chosen) == count:
            return chosen
    return chosen + [palette[rng.integers(len(palette))] for _ in range(count - len(chosen))]


def _kit(shirt, shorts, socks, skin, hair, boots, long_sleeves=False, trousers=False) -> np.ndarray:
    """(8, 3) colours of the parts SHIRT, SLEEVE, SHORTS, THIGH, SOCKS, BOOTS, SKIN, HAIR."""
    return np.array(
        [
            shirt,
            shirt if long_sleeves else skin,
            shorts,
            shorts if trousers else skin,
            shorts if trousers else socks,
            boots,
            skin,
            hair,
        ]
    )


def _sample_pose(rng: np.random.Generator, kind: str) -> dict[str, float]:
    u = rng.uniform
    pose = dict.fromkeys(POSE_FIELDS, 0.0)
    pose.update(abduct_l=u(0, 0.08), abduct_r=u(0, 0.08), twist=rng.normal(0, 0.15), arm_out_l=u(0.03, 0.15))
    pose.update(arm_out_r=u(0.03, 0.15), toe_point=0.2)
    front, back = ("l", "r") if rng.random() < 0.5 else ("r", "l")
    if kind in ("standing", "arms_folded"):
        pose.update({f"hip_{front}": u(-0.05, 0.2), f"hip_{back}": u(-0.15, 0.05), "lean": u(-0.05, 0.12)})
        pose.update({f"knee_{front}": u(0, 0.25), f"knee_{back}": u(0, 0.15)})
        if kind == "standing":
            pose.update(arm_l=u(-0.2, 0.3), arm_r=u(-0.2, 0.3), elbow_l=u(0.1, 0.6), elbow_r=u(0.1, 0.6))
        else:
            pose.update(arm_l=u(0.3, 0.5), arm_r=u(0.3, 0.5), elbow_l=u(1.8, 2.2), elbow_r=u(1.8, 2.2))
            pose.update(arm_out_l=u(0.0, 0.1), arm_out_r=u(0.0, 0.1))
    elif kind == "walking":
        swing = u(0.2, 0.45)
        pose.update({f"hip_{front}": swing, f"hip_{back}": -0.7 * swing, "lean": u(0, 0.1)})
        pose.update({f"knee_{front}": u(0.05, 0.2), f"knee_{back}": u(0.2, 0.6)})
        pose.update({f"arm_{back}": u(0.1, 0.4), f"arm_{front}": -u(0.1, 0.3), "elbow_l": u(0.2, 0.6)})
        pose.update(elbow_r=u(0.2, 0.6))
    elif kind == "running":
        pose.update({f"hip_{front}": u(0.4, 0.9), f"hip_{back}": -u(0.2, 0.6), "lean": u(0.12, 0.35)})
        pose.update({f"knee_{front}": u(0.3, 1.0), f"knee_{back}": u(0.9, 1.9), "toe_point": 1.0})
        pose.update({f"arm_{back}": u(0.4, 0.9), f"arm_{front}": -u(0.3, 0.7), "elbow_l": u(1.2, 1.7)})
        pose.update(elbow_r=u(1.2, 1.7), lift=u(0, 0.08) if rng.random() < 0.4 else 0.0)
    elif kind == "leaning":
        hips, knees = u(0.3, 0.7), u(0.3, 0.7)
        pose.update(hip_l=hips + u(-0.1, 0.1), hip_r=hips + u(-0.1, 0.1), knee_l=knees, knee_r=knees)
        pose.update(lean=u(0.5, 1.0), arm_l=u(0.6, 1.2), arm_r=u(0.6, 1.2), elbow_l=u(0, 0.4), elbow_r=u(0, 0.4))
    elif kind == "crouching":
        hips, knees = u(1.2, 1.8), u(1.8, 2.3)
        pose.update(hip_l=hips + u(-0.15, 0.15), hip_r=hips + u(-0.15, 0.15), knee_l=knees, knee_r=knees)
        pose.update(lean=u(0.3, 0.8), arm_l=u(0.3, 1.0), arm_r=u(0.3, 1.0), elbow_l=u(0.4, 1.2))
        pose.update(elbow_r=u(0.4, 1.2), abduct_l=u(0.1, 0.3), abduct_r=u(0.1, 0.3))
    elif kind == "keeper":
        hips, knees = u(0.3, 0.6), u(0.5, 0.9)
        pose.update(hip_l=hips, hip_r=hips, knee_l=knees, knee_r=knees, lean=u(0.3, 0.6))
        pose.update(abduct_l=u(0.1, 0.25), abduct_r=u(0.1, 0.25), arm_l=u(0.3, 0.8), arm_r=u(0.3, 0.8))
        pose.update(arm_out_l=u(0.3, 0.7), arm_out_r=u(0.3, 0.7), elbow_l=u(0.3, 0.8), elbow_r=u(0.3, 0.8))
    else:
        raise ValueError(f"unknown pose kind {kind!r}")
    return pose


def _roles(rng: np.random.Generator, settings: SceneSettings, ground: dict[str, np.ndarray]) -> list[tuple[str, str]]:
    """(role, ground region) of each person of a frame: officials and people off the pitch first, then players."""
    total = int(rng.integers(settings.people[0], settings.people[1] + 1))
    people = [(REFEREE, "pitch")]
    for line, chance in (("touchline", 0.6), ("near_touchline", 0.4)):  # the assistant referees
        if len(ground[line]) and rng.random() < chance:
            people.append((REFEREE, line))
    if len(ground["box"]) and rng.random() < 0.8:
        people.append((GOALKEEPER, "box"))
    for region, (lo, hi), chance in (
        ("near_side", settings.near_side, settings.near_side_prob),
        ("outside", settings.bystanders, 1.0),
    ):
        if len(ground[region]) and rng.random() < chance:
            people += [(BYSTANDER, region)] * int(rng.integers(lo, hi + 1))
    people = people[:total]
    return people + [(PLAYER, "pitch")] * (total - len(people))


def _positions(rng, people: list[tuple[str, str]], ground: dict[str, np.ndarray], settings: SceneSettings):
    """(P, 2) ground positions: players spread and gathered around the play, a cluster now and then and a few
    in the near third; everyone else in their own region."""
    pitch = ground["pitch"] if len(ground["pitch"]) else ground["near_third"]
    taken: list[np.ndarray] = []
    out = np.zeros((len(people), 2))
    players = [i for i, (role, _) in enumerate(people) if role == PLAYER]
    if players and len(pitch):
        wanted = len(players)
        near_third = int(rng.binomial(wanted, settings.near_third)) if len(ground["near_third"]) else 0
        cluster: list[np.ndarray] = []
        if rng.random() < settings.cluster_prob:
            centre = _pick(rng, pitch, 1)[0]
            size = min(wanted - near_third, int(rng.integers(3, 7)))
            cluster = _separate(centre + rng.normal(0, 0.9, (40, 2)), [], size, 0.45)
        # Half of the others near the play (the walkable grid keeps them in the frame), half anywhere.
        focus = _pick(rng, pitch, 1)[0]
        near = pitch[np.linalg.norm(pitch - focus, axis=1) < 15.0]
        rest = wanted - near_third - len(cluster)
        pool = np.concatenate([_pick(rng, near if len(near) else pitch, 3 * rest), _pick(rng, pitch, 3 * rest)])
        chosen = cluster + _separate(pool[rng.permutation(len(pool))], cluster, rest, 0.8)
        chosen += _separate(_pick(rng, ground["near_third"], 6 * near_third), chosen, near_third, 0.8)
        for slot, point in zip(players, chosen, strict=False):
            out[slot] = point
            taken.append(point)
        players = players[len(chosen) :]  # those the separation could not place: anywhere on the pitch
    for i, (role, region) in enumerate(people):
        if role == PLAYER and i not in players:
            continue
        source = ground[region] if len(ground[region]) else pitch
        point = _separate(_pick(rng, source, 30), taken, 1, 0.8) or [_pick(rng, source, 1)[0]]
        out[i] = point[0]
        taken.append(point[0])
    return out


def _people(rng: np.random.Generator, arena: Arena, ground, settings: SceneSettings):
    """Roles, (P, 25, 3) world points of the figures, (P,) statures and (P, 8, 3) lit part colours."""
    people = _roles(rng, settings, ground)
    roles = [role for role, _ in people]
    positions = _positions(rng, people, ground, settings)
    count = len(roles)
    stature = np.clip(rng.normal(1.80, 0.075, count), 1.6, 2.0)
    kinds = [rng.choice(list(POSE_WEIGHTS[r]), p=list(POSE_WEIGHTS[r].values())) for r in roles]
    poses = [_sample_pose(rng, str(k)) for k in kinds]
    pose = {name: np.array([p[name] for p in poses]) for name in POSE_FIELDS}
    focus = positions.mean(axis=0) if count else np.zeros(2)
    towards = np.arctan2(focus[1] - positions[:, 1], focus[0] - positions[:, 0])
    heading = np.where(rng.random(count) < 0.5, towards + rng.normal(0, 0.8, count), rng.uniform(-np.pi, np.pi, count))
    # Bystanders mostly watch the pitch.
    bystander = np.array([r == BYSTANDER for r in roles], bool)
    heading[bystander] = np.arctan2(-positions[bystander, 1], -positions[bystander, 0]) + rng.normal(0, 0.6)
    points = place_figures(figure_joints(stature, pose), positions, heading)

    home, away = _distinct_colours(rng, KIT_COLOURS, [], 2)
    keeper, referee = _distinct_colours(rng, BRIGHT_COLOURS, [home, away], 2)
    shorts_home = home if rng.random() < 0.4 else KIT_COLOURS[rng.integers(len(KIT_COLOURS))]
    shorts_away = away if rng.random() < 0.4 else KIT_COLOURS[rng.integers(len(KIT_COLOURS))]
    team = rng.random(count) < 0.5
    colours = np.zeros((count, NUM_PARTS, 3))
    for i, role in enumerate(roles):
        skin = SKIN_TONES[rng.integers(len(SKIN_TONES))]
        hair = HAIR_COLOURS[rng.integers(len(HAIR_COLOURS))]
        boots = np.array([25.0, 25.0, 25.0]) if rng.random() < 0.6 else np.array([230.0, 230.0, 230.0])
        if role == PLAYER:
            shirt, shorts = (home, shorts_home) if team[i] else (away, shorts_away)
            colours[i] = _kit(shirt, shorts, shirt, skin, hair, boots)
        elif role == GOALKEEPER:
            colours[i] = _kit(keeper, keeper * 0.6, keeper, skin, hair, boots, long_sleeves=True)
        elif role == REFEREE:
            colours[i] = _kit(referee, np.array([20.0, 20, 20]), np.array([20.0, 20, 20]), skin, hair, boots)
        else:
            top = (BRIGHT_COLOURS if rng.random() < 0.4 else KIT_COLOURS)[rng.integers(6)]
            trousers = np.array([[40, 40, 45], [30, 40, 70], [90, 80, 70]][rng.integers(3)], float)
            colours[i] = _kit(
                top, trousers, trousers, skin, hair, boots, long_sleeves=rng.random() < 0.6, trousers=True
            )
    look = arena.look
    light = look["brightness"] * look["tint"] * rng.uniform(0.88, 1.08, (count, 1))
    if look["shadow"]:
        a = look["shadow_direction"]
        side = np.cos(a) * positions[:, 0] + np.sin(a) * positions[:, 1] - look["shadow_offset"]
        light = light * (1 - (1 - look["shadow_strength"]) * np.clip(side + 0.5, 0, 1))[:, None]
    colours = np.clip(colours * light[:, None, :], 0, 255)
    return roles, points, stature, colours, positions


def _goal(arena: Arena) -> Drawable:
    """The goal of the seen half (posts, crossbar, back frame) as an occluder."""
    y0 = -arena.half_sign * arena.pitch_length / 2
    y1 = y0 - arena.half_sign * GOAL_DEPTH
    w, h = GOAL_HALF_WIDTH, GOAL_HEIGHT
    bars = [
        [[-w, y0, 0], [-w, y0, h]],
        [[w, y0, 0], [w, y0, h]],
        [[-w, y0, h], [w, y0, h]],
        [[-w, y0, h], [-w, y1, 0]],
        [[w, y0, h], [w, y1, 0]],
        [[-w, y1, 0], [w, y1, 0]],
    ]
    colour = np.clip(np.array([235.0, 235, 235]) * arena.look["brightness"] * arena.look["tint"], 0, 255)
    return Drawable(
        ends=np.asarray(bars, dtype=np.float64),
        radii=np.array([0.06, 0.06, 0.06, 0.03, 0.03, 0.03]),
        colours=np.repeat(colour[None], 6, axis=0),
        label=255,
    )


def render_frame(arena: Arena, width: int, height: int, rng: np.random.Generator, settings: SceneSettings):
    """One frame: (H, W, 3) uint8 RGB and its annotations (no ids yet), plus the image record's calibration."""
    scale = settings.supersample
    canvas = _CACHE.background(arena, width, height, scale).copy()
    big_h, big_w = canvas.shape[:2]
    labels = np.zeros((big_h, big_w), np.uint8)
    ground = _CACHE.ground(arena, width, height)
    roles, points, stature, colours, positions = _people(rng, arena, ground, settings)
    look = arena.look
    draw_ground_shadows(
        canvas,
        arena.camera_matrix,
        arena.dist_poly,
        positions,
        stature * (0.35 + 0.9 * (1 - look["shadow_strength"])) + 0.2,
        look["shadow_direction"] + np.pi,
        0.35,
    )
    drawables = [
        Drawable(
            ends=np.stack([points[i, CAPSULE_A], points[i, CAPSULE_B]], axis=1),
            radii=CAPSULE_RADIUS * stature[i],
            colours=colours[i, CAPSULE_PART],
            label=i + 1,
        )
        for i in range(len(roles))
    ]
    drawables.append(_goal(arena))
    raster = rasterize(canvas, labels, arena.camera_matrix, arena.dist_poly, drawables)

    pelvis = points[:, 0]
    kp3d = np.concatenate([pelvis, np.concatenate([pelvis[:, :2], np.zeros((len(pelvis), 1))], 1)], axis=0)
    kp2d = project_to_image(arena.camera_matrix, arena.dist_poly, kp3d, width, height) if len(pelvis) else kp3d
    annotations = []
    min_pixels = settings.min_visible_area * scale * scale
    for i, role in enumerate(roles):
        if raster.visible[i] < max(min_pixels, 1):
            continue  # hidden behind others or outside the frame
        x0, y0, x1, y1 = (int(v) for v in raster.boxes[i])
        ground_uv, pelvis_uv = kp2d[len(roles) + i], kp2d[i]
        annotations.append(
            {
                "category_id": 1,
                "bbox": [x0 / scale, y0 / scale, (x1 + 1 - x0) / scale, (y1 + 1 - y0) / scale],
                "area": raster.visible[i] / scale**2,
                "keypoints": [
                    [float(pelvis_uv[0]), float(pelvis_uv[1]), 1],
                    [float(ground_uv[0]), float(ground_uv[1]), 1],
                ],
                "keypoints_3d": [[*map(float, pelvis[i]), 1.0], [float(pelvis[i, 0]), float(pelvis[i, 1]), 0.0, 1.0]],
                "position_on_pitch": [float(pelvis[i, 0]), float(pelvis[i, 1])],
                "player_type": role,
                "visibility": float(raster.visible[i] / max(raster.total[i], 1)),
            }
        )
    image = cv2.resize(canvas, (width, height), interpolation=cv2.INTER_AREA) if scale > 1 else canvas
    # Per-frame exposure and sensor noise (OpenCV's generator seeded from the frame's own stream).
    gain = rng.uniform(0.94, 1.06) * rng.uniform(0.98, 1.02, 3)
    lut = np.clip(np.arange(256)[:, None] * gain[None], 0, 255).astype(np.uint8)[:, None, :]
    image = cv2.LUT(image, lut)
    noise = np.empty(image.shape[:2], np.int16)
    cv2.setRNGSeed(int(rng.integers(2**31)))
    cv2.randn(noise, 0, float(rng.uniform(*settings.noise)))
    # Luminance noise (the same in the three channels): a third of the cost of independent channels.
    image = cv2.add(image, cv2.merge([noise, noise, noise]), dtype=cv2.CV_8U)
    return image, annotations


# ----------------------------------------------------------------------------------------------------------
# A split.


def frame_seed(seed: int, split: str, index: int) -> np.random.SeedSequence:
    return seed_sequence(seed, "frame", split, index)


def frame_arenas(seed: int, split: str, num_images: int, num_split_arenas: int) -> np.ndarray:
    """(N,) index into the split's arenas of each frame: a stream of its own, so it is known up front."""
    rng = np.random.default_rng(seed_sequence(seed, "arena-of-frame", split))
    return rng.integers(num_split_arenas, size=num_images)


def image_record(index: int, arena: Arena, width: int, height: int) -> dict[str, Any]:
    return {
        "id": index,
        "file_name": f"{index:06d}.jpg",
        "width": width,
        "height": height,
        "camera_matrix": arena.camera_matrix.tolist(),
        "dist_poly": arena.dist_poly.tolist(),
        "undist_poly": arena.undist_poly.tolist(),
        "arena": arena.index,
    }


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes (libjpeg is deterministic: same pixels, same bytes)."""
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError(f"JPEG encoding failed for a {image.shape} frame")
    return encoded.tobytes()


_WORKER: dict[str, Any] = {}


def _init_worker(state: dict[str, Any]) -> None:
    _WORKER.clear()
    _WORKER.update(state)


def _init_pool_worker(state: dict[str, Any]) -> None:
    cv2.setNumThreads(1)  # the pool is the parallelism; OpenCV's threads would oversubscribe the cores
    _init_worker(state)


def _make_frame(task: tuple[int, int]) -> tuple[dict, list[dict]]:
    """Render, encode and write frame ``index`` (in the split's arena ``which``); returns its record and people."""
    index, which = task
    state = _WORKER
    rng = np.random.default_rng(frame_seed(state["seed"], state["split"], index))
    arena: Arena = state["arenas"][which]
    width, height, settings = state["width"], state["height"], state["settings"]
    image, annotations = render_frame(arena, width, height, rng, settings)
    if state["frame_size"] != (width, height):
        # The full-HD download: the same frame rendered at the annotation size, then area-downsampled.
        image = cv2.resize(image, state["frame_size"], interpolation=cv2.INTER_AREA)
    encoded = encode_jpeg(image, settings.jpeg_quality)
    record = image_record(index, arena, width, height)
    with atomic_write(Path(state["image_dir"]) / record["file_name"], "wb") as handle:
        handle.write(encoded)
    return record, annotations


def generate(
    out_dir: str | os.PathLike,
    split: str,
    num_images: int,
    width: int = 960,
    height: int = 540,
    seed: int = 0,
    *,
    num_arenas: int = NUM_ARENAS,
    arena_splits: Mapping[str, Sequence[int]] | None = None,
    workers: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    frames: str = "full",
    annotation_file: str | os.PathLike | None = None,
    **scene: Any,
) -> Path:
    """Write split ``split`` of a synthetic benchmark under ``out_dir``; returns its annotation file.

    ``scene`` holds the :class:`SceneSettings` fields (people, bystanders, cluster_prob, supersample,
    jpeg_quality, noise, min_visible_area). A split whose annotation file exists is finished: generating it
    again raises ``FileExistsError`` unless ``overwrite``. Frames of an unfinished split are redone.
    ``frames="half"`` writes the frames at half the annotated ``width`` x ``height`` (the full-HD download);
    ``annotation_file`` puts the annotation file elsewhere than ``annotations/<split>.json``.
    """
    settings = SceneSettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in scene.items()})
    arena_splits = {k: [int(i) for i in v] for k, v in (arena_splits or DEFAULT_ARENA_SPLITS).items()}
    check_arena_splits(arena_splits, num_arenas)
    if split not in arena_splits:
        raise ValueError(f"split {split!r} has no arenas: arena_splits has {sorted(arena_splits)}")
    if num_images < 0 or width < 16 or height < 16:
        raise ValueError(f"expected num_images >= 0 and a frame of at least 16x16, got {num_images}, {width}x{height}")
    frame_size = ReleaseSettings(frames=frames).frame_size(int(width), int(height))
    root = Path(out_dir)
    ann_file = Path(annotation_file) if annotation_file else annotation_path(root, split)
    if ann_file.exists():
        if not overwrite:
            raise FileExistsError(f"{ann_file}: split {split!r} is already generated; pass overwrite=True to redo it")
        ann_file.unlink()
    folder = image_dir(root, split)
    if folder.exists():
        shutil.rmtree(folder)  # leftovers of an unfinished run or of the split being overwritten
    folder.mkdir(parents=True)
    state = {
        "seed": int(seed),
        "split": split,
        "arenas": [make_arena(seed, i) for i in arena_splits[split]],
        "width": int(width),
        "height": int(height),
        "frame_size": frame_size,
        "settings": settings,
        "image_dir": str(folder),
    }
    # Frames grouped by arena, so that each worker ray-traces few arena backgrounds.
    which = frame_arenas(seed, split, num_images, len(state["arenas"]))
    tasks = sorted(zip(range(num_images), which.tolist(), strict=True), key=lambda t: (t[1], t[0]))
    bar = tqdm(total=num_images, desc=f"synthetic {split}", unit="frame", disable=not progress)
    results: list[tuple[dict, list[dict]]] = []
    # A worker process costs seconds to start and to trace its arenas: only worth it for a few frames each.
    processes = min(int(workers), num_images // FRAMES_PER_PROCESS)
    if processes <= 1:
        saved = dict(_WORKER)
        _init_worker(state)
        try:
            for task in tasks:
                results.append(_make_frame(task))
                bar.update()
        finally:
            _WORKER.clear()
            _WORKER.update(saved)
    else:
        context = multiprocessing.get_context("spawn")
        chunk = max(1, num_images // (4 * processes))
        with context.Pool(processes, initializer=_init_pool_worker, initargs=(state,)) as pool:
            for result in pool.imap(_make_frame, tasks, chunksize=chunk):
                results.append(result)
                bar.update()
    bar.close()
    images, annotations = [], []
    for record, people in sorted(results, key=lambda r: r[0]["id"]):
        images.append(record)
        for person in people:
            annotations.append({"id": len(annotations), "image_id": record["id"], **person})
    data = {"images": images, "annotations": annotations, "categories": CATEGORIES}
    write_annotations(ann_file, data)
    log.info("wrote %s: %d frames, %d people", ann_file, len(images), len(annotations))
    return ann_file


# ----------------------------------------------------------------------------------------------------------
# The dataset of a `data` config, generated once.


def _plain(cfg: Mapping | DictConfig) -> dict[str, Any]:
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    return dict(cfg)


def generation_settings(data_cfg: Mapping | DictConfig) -> dict[str, Any]:
    """The keys of a ``data`` node that decide the files (all but name, root, splits, workers).

    ``release`` enters only when it differs from the defaults, so the roots made before it existed keep
    their hash.
    """
    settings = {k: v for k, v in _plain(data_cfg).items() if k not in NON_GENERATION_KEYS}
    release = ReleaseSettings.from_config(settings.pop("release", None))
    if not release.is_default:
        settings["release"] = release.as_dict()
    settings["generator_version"] = GENERATOR_VERSION
    return settings


def dataset_root(data_cfg: Mapping | DictConfig, data_dir: str | os.PathLike | None = None) -> Path:
    """``<data.root>/<W>x<H>-<hash of the settings>`` (``data.root`` defaults to ``<data_dir>/synthetic``)."""
    cfg = _plain(data_cfg)
    base = cfg.get("root") or (Path(data_dir) / "synthetic" if data_dir else None)
    if base is None:
        raise ValueError("data config: field 'root' is missing and no data_dir was given")
    settings = generation_settings(cfg)
    return Path(base) / f"{cfg.get('width', 960)}x{cfg.get('height', 540)}-{config_hash(settings)}"


def _split_kwargs(cfg: dict[str, Any], split: str) -> dict[str, Any]:
    counts = cfg.get("num_images", {})
    if split not in counts:
        raise ValueError(f"data.num_images: no frame count for split {split!r} (has {sorted(counts)})")
    known = set(SceneSettings.__dataclass_fields__)
    return {
        "num_images": int(counts[split]),
        "width": int(cfg.get("width", 960)),
        "height": int(cfg.get("height", 540)),
        "seed": int(cfg.get("seed", 0)),
        "num_arenas": int(cfg.get("num_arenas", NUM_ARENAS)),
        "arena_splits": cfg.get("arena_splits") or DEFAULT_ARENA_SPLITS,
        "workers": int(cfg.get("workers", 1)),
        **{k: v for k, v in cfg.items() if k in known},
    }


def ensure_dataset(
    data_cfg: Mapping | DictConfig,
    data_dir: str | os.PathLike | None = None,
    splits: Sequence[str] | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """The root of the synthetic dataset of ``data_cfg``, generating its missing ``splits`` first.

    Concurrent callers serialize on a file lock beside the root. A split is complete when its annotation
    files exist and the manifest (``synthetic.json``, written after them) lists it; a split killed half way
    is detected and regenerated. ``overwrite`` regenerates the requested splits anyway.

    ``data.release`` (see :class:`ReleaseSettings`) writes the release's published form: the challenge
    without ground truth beside its private file, half-size frames, the ``mini`` split (made with train,
    or from it when ``mini`` is asked for) and the download's zips in :func:`archive_dir` (redone whenever the
    finished splits change).
    """
    cfg = _plain(data_cfg)
    root = dataset_root(cfg, data_dir)
    release = release_settings(cfg)
    wanted = list(splits or cfg.get("splits") or SPLITS)
    if MINI in wanted and not release.mini:
        raise ValueError("split 'mini' needs data.release.mini > 0 (the number of train frames it holds)")
    if release.mini and ("train" in wanted or MINI in wanted):
        # mini is made from train: train first, mini last.
        wanted = ["train"] + [s for s in wanted if s not in ("train", MINI)] + [MINI]
        train_frames = int(cfg.get("num_images", {}).get("train", 0))
        if release.mini > train_frames:
            raise ValueError(f"data.release.mini={release.mini}: expected at most data.num_images.train={train_frames}")
    manifest_path = root / MANIFEST

    def read_manifest() -> dict[str, Any]:
        return read_json(manifest_path) if manifest_path.is_file() else {}

    def done(manifest: dict[str, Any]) -> dict[str, Any]:
        return {
            s: v
            for s, v in manifest.get("splits", {}).items()
            if all(path.is_file() for path in split_files(root, s, release))
        }

    def packed(manifest: dict[str, Any]) -> bool:
        zips = manifest.get("archives")
        return (
            zips is not None
            and zips["splits"] == sorted(done(manifest))
            and all((archive_dir(root) / name).is_file() for name in zips["files"])
        )

    def complete(manifest: dict[str, Any]) -> bool:
        return all(s in done(manifest) for s in wanted) and (not release.zips or packed(manifest))

    if not overwrite and complete(read_manifest()):
        return root
    root.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(root) + ".lock"):
        manifest = read_manifest()
        finished = done(manifest)
        for split in wanted:
            if split in finished and not overwrite:
                continue
            log.info("generating synthetic split %s into %s", split, root)
            if split == MINI:
                write_mini(root, release.mini)
                finished[split] = {"num_images": release.mini}
            else:
                kwargs = _split_kwargs(cfg, split)
                private = release.layout and split == CHALLENGE
                annotation_file = private_annotation_path(root) if private else None
                generate(
                    root,
                    split,
                    overwrite=True,
                    progress=progress,
                    frames=release.frames,
                    annotation_file=annotation_file,
                    **kwargs,
                )
                if private:
                    publish_challenge(root)
                finished[split] = {"num_images": kwargs["num_images"]}
            manifest = {"settings": generation_settings(cfg), "splits": finished}
            write_json(manifest_path, manifest, indent=2)
        if release.zips and (overwrite or not packed(manifest)):
            log.info("packing %s as the download's archives into %s", root, archive_dir(root))
            archives = pack_release(root, archive_dir(root), sorted(finished))
            manifest = {**manifest, "archives": {"splits": sorted(finished), "files": [p.name for p in archives]}}
            write_json(manifest_path, manifest, indent=2)
    return root
