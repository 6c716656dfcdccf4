"""Rasterization of the synthetic frames: the static arena background and the articulated people.

The background is ray-traced once per arena and resolution (every pixel's ray through the lens meets the
pitch, the boards, the stands, the roof or the sky), with analytic anti-aliasing of the mowing stripes and
the markings, so that lines curve exactly as the lens bends them. People are 3D capsules projected through
the same camera and filled with OpenCV polygons on a supersampled canvas, back to front, together with a
label buffer that tells which person owns each pixel (visible area and box).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from synloc_exp.data.synthetic.arenas import CROWD_COLOURS, LINE_WIDTH, SKIN_TONES, Arena, pitch_lines, texture_hash
from synloc_exp.geometry import camera_handedness, project_to_image

SUBPIXEL_BITS = 4  # cv2 fixed-point vertices: 1/16 pixel
_INF = np.inf


def pixel_rays(arena: Arena, width: int, height: int, rows: tuple[int, int] | None = None) -> np.ndarray:
    """(3, R, W) float32 unit world directions of the viewing rays of the pixel centres of ``rows``."""
    row0, row1 = rows or (0, height)
    nx = (np.arange(width, dtype=np.float64) - (width - 1) / 2) / width
    ny = (np.arange(row0, row1, dtype=np.float64) - (height - 1) / 2) / width
    r_img = np.sqrt(nx[None] ** 2 + ny[:, None] ** 2)
    angle = np.minimum(np.polyval(arena.undist_poly, r_img), np.radians(89.0))
    scale = np.tan(angle) / np.maximum(r_img, 1e-12)
    x, y = (nx[None] * scale).astype(np.float32), (ny[:, None] * scale).astype(np.float32)
    # A world point C + mu * d has camera z = mu * (R d)_z; it is in front when sign(det R) * z > 0.
    # R is orthogonal (det -1 in the release's convention), so R^-1 (x, y, 1) = x R0 + y R1 + R2, of norm
    # sqrt(x^2 + y^2 + 1).
    rotation = (camera_handedness(arena.camera_matrix) * arena.camera_matrix[:, :3]).astype(np.float32)
    norm = np.sqrt(x * x + y * y + 1)
    return np.stack([(x * rotation[0, k] + y * rotation[1, k] + rotation[2, k]) / norm for k in range(3)])


def _plane_hit(origin, dirs, axis: int, value: float):
    """Distance along unit rays to the plane ``coord[axis] = value`` (inf where parallel or behind)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = np.float32(value - origin[axis]) / dirs[axis]
    return np.where(mu > 1e-6, mu, np.float32(_INF))


def _incline_hit(origin, dirs, axis: int, start: float, sign: float, slope: float):
    """Rays against the stand plane ``sign * coord[axis] = start + z / tan(slope)``."""
    k = 1.0 / np.tan(slope)
    denominator = np.float32(sign) * dirs[axis] - np.float32(k) * dirs[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = np.float32(start + k * origin[2] - sign * origin[axis]) / denominator
    return np.where(mu > 1e-6, mu, np.float32(_INF))


def _box_square_wave(t: np.ndarray, half_window: np.ndarray) -> np.ndarray:
    """Mean of the +-1 square wave (period 2) over [t - h, t + h]: exact box-filtered stripes."""

    def integral(x):
        f = np.mod(x, 2.0)
        return np.where(f < 1.0, f, 2.0 - f)

    h = np.maximum(half_window, 1e-6)
    return (integral(t + h) - integral(t - h)) / (2 * h)


def _coverage(distance, half_width: float, footprint):
    """Share of a pixel (``footprint`` metres wide across the line) covered by a line of given half width."""
    lo = np.maximum(-half_width, distance - footprint / 2)
    hi = np.minimum(half_width, distance + footprint / 2)
    return np.clip((hi - lo) / np.maximum(footprint, 1e-6), 0.0, 1.0)


def _markings(arena: Arena, x, y, jac) -> np.ndarray:
    """(M,) painted-line coverage of ground points (x, y) with pixel Jacobian ``jac`` (M, 2, 2)."""
    segments, circles, arcs, spots = pitch_lines(arena.pitch_length, arena.pitch_width)
    hw = LINE_WIDTH / 2
    hl, hwid = arena.pitch_length / 2, arena.pitch_width / 2
    cover = np.zeros_like(x)
    margin = 3.0  # metres: beyond it even the widest pixel footprint does not reach the line

    def near(x0, x1, y0, y1):
        return np.flatnonzero((x > x0 - margin) & (x < x1 + margin) & (y > y0 - margin) & (y < y1 + margin))

    def paint(idx, distance, nx, ny, half_width=hw):
        # Width of the pixel square projected on the line normal: |dD/du| + |dD/dv|.
        j = jac[idx]
        footprint = np.abs(nx * j[:, 0, 0] + ny * j[:, 1, 0]) + np.abs(nx * j[:, 0, 1] + ny * j[:, 1, 1])
        cover[idx] = np.maximum(cover[idx], _coverage(distance, half_width, footprint))

    for (ax, ay), (bx, by) in segments:
        idx = near(min(ax, bx), max(ax, bx), min(ay, by), max(ay, by))
        px, py = x[idx], y[idx]
        ex, ey = bx - ax, by - ay
        length2 = ex * ex + ey * ey
        t = np.clip(((px - ax) * ex + (py - ay) * ey) / length2, 0.0, 1.0)
        scale = np.sqrt(length2)
        paint(idx, np.hypot(px - (ax + t * ex), py - (ay + t * ey)), -ey / scale, ex / scale)
    radial = [(cx, cy, r, -1) for cx, cy, r in circles] + [(cx, cy, r, int(k)) for cx, cy, r, k in arcs]
    radial += [(cx, cy, 0.0, -2) for cx, cy in spots]
    for cx, cy, radius, kind in radial:
        idx = near(cx - radius, cx + radius, cy - radius, cy + radius)
        if kind == 0:  # the penalty arc is painted outside the penalty area only
            idx = idx[np.abs(y[idx]) < hl - 16.5]
        elif kind == 1:  # corner arcs inside the pitch
            idx = idx[(np.abs(x[idx]) <= hwid) & (np.abs(y[idx]) <= hl)]
        dx, dy = x[idx] - cx, y[idx] - cy
        rho = np.maximum(np.hypot(dx, dy), 1e-9)
        if kind == -2:  # a spot: a disc of radius 0.11 m
            paint(idx, rho, dx / rho, dy / rho, 0.11)
        else:
            paint(idx, np.abs(rho - radius), dx / rho, dy / rho)
    return cover * arena.look["line_wear"]


def _ground_colour(arena: Arena, x, y, jac) -> np.ndarray:
    look = arena.look
    hl, hwid = arena.pitch_length / 2, arena.pitch_width / 2
    stripe_width = arena.pitch_length / look["stripe_count"]
    if look["stripe_axis"] == 0:
        coord, grad = y / stripe_width, np.abs(jac[:, 1, 0]) + np.abs(jac[:, 1, 1])
    else:
        coord, grad = x / stripe_width, np.abs(jac[:, 0, 0]) + np.abs(jac[:, 0, 1])
    stripes = _box_square_wave(coord, grad / stripe_width / 2)
    patches = np.zeros_like(x)
    for (kx, ky), phase in zip(look["patch_waves"], look["patch_phase"], strict=True):
        patches += np.sin(kx * x + ky * y + phase)
    shade = 1.0 + look["stripe_contrast"] * stripes + look["patch_amplitude"] * patches / 2
    grass = look["grass"][None] * shade[:, None]
    runoff = look["runoff"]
    on_grass = (np.abs(x) <= hwid + runoff) & (np.abs(y) <= hl + runoff)
    colour = np.where(on_grass[:, None], grass, look["surround"][None])
    lines = _markings(arena, x, y, jac)[:, None] * on_grass[:, None]
    return colour * (1 - lines) + look["line_colour"][None] * lines


def _board_colour(arena: Arena, along, z) -> np.ndarray:
    look = arena.look
    panel = np.floor(along / look["panel_length"])
    seed = look["texture_seed"]
    palette = look["ad_palette"]
    base = palette[texture_hash(panel, np.zeros_like(panel), seed) % len(palette)]
    local = along / look["panel_length"] - panel
    glyph = texture_hash(np.floor(along * 3.0), panel, seed + 1) % 4 != 0
    band = (z > 0.3 * look["board_height"]) & (z < 0.7 * look["board_height"]) & (local > 0.1) & (local < 0.9)
    text_colour = np.where(base.mean(axis=1, keepdims=True) > 128, 25.0, 235.0)
    colour = np.where((glyph & band)[:, None], text_colour, base)
    return np.where((z < 0.08 * look["board_height"])[:, None], 30.0, colour)


def _crowd_colour(arena: Arena, along, up) -> np.ndarray:
    """Seat rows with person-like clutter (shirt and head blobs at the scale of real spectators)."""
    look = arena.look
    seed = look["texture_seed"]
    row = np.floor(up / 0.8)
    col = np.floor(along / 0.55 + 0.5 * np.mod(row, 2))
    fa = along / 0.55 + 0.5 * np.mod(row, 2) - col
    fb = up / 0.8 - row
    h = texture_hash(row, col, seed + 2)
    occupied = (h % 1000) < look["occupancy"] * 1000
    home = ((h >> np.uint32(10)) % 1000) < look["crowd_home_share"] * 1000
    shirt = np.where(home[:, None], look["crowd_home"][None], CROWD_COLOURS[(h >> np.uint32(20)) % 12])
    skin = SKIN_TONES[(h >> np.uint32(4)) % len(SKIN_TONES)]
    torso = ((fa - 0.5) / 0.36) ** 2 + ((fb - 0.32) / 0.3) ** 2 < 1
    head = ((fa - 0.5) / 0.19) ** 2 + ((fb - 0.76) / 0.19) ** 2 < 1
    seat = look["seat_colour"][None] * np.where(fb < 0.15, 0.6, 1.0)[:, None]
    colour = np.where((occupied & torso)[:, None], shirt, seat)
    return np.where((occupied & head)[:, None], skin, colour)


BAND_PIXELS = 1 << 21  # pixels ray-traced at once: bounds the memory of 4K frames


def render_background(arena: Arena, width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the empty arena as the camera sees it, lit, vignetted and slightly blurred.

    Traced in bands of rows with a one-row halo, so the result does not depend on the band size.
    """
    rows = max(1, BAND_PIXELS // width)
    image = np.empty((height, width, 3), dtype=np.float32)
    for row0 in range(0, height, rows):
        row1 = min(height, row0 + rows)
        lo, hi = max(0, row0 - 1), min(height, row1 + 1)
        band = _trace(arena, width, height, lo, hi)
        image[row0:row1] = band[row0 - lo : row0 - lo + row1 - row0]
    look = arena.look
    noise = np.random.default_rng(look["texture_seed"]).standard_normal((height, width, 1), dtype=np.float32)
    image *= 1 + 0.03 * noise
    image *= look["brightness"] * look["tint"][None, None]
    xx = ((np.arange(width, dtype=np.float32) - (width - 1) / 2) / (width / 2)) ** 2
    yy = ((np.arange(height, dtype=np.float32) - (height - 1) / 2) / (width / 2)) ** 2
    radius2 = (yy[:, None] + xx[None])[..., None]
    image *= 1 - look["vignette"] * radius2 / 1.3
    out = np.clip(image, 0, 255).astype(np.uint8)
    return cv2.GaussianBlur(out, (0, 0), sigmaX=0.5 * max(1.0, width / 1920))


def _trace(arena: Arena, width: int, height: int, row0: int, row1: int) -> np.ndarray:
    """(row1 - row0, W, 3) float colours of the rows [row0, row1) before lighting and optics."""
    look = arena.look
    origin = arena.camera_position
    dirs = pixel_rays(arena, width, height, (row0, row1))
    shape = dirs.shape[1:]
    hl, hwid = arena.pitch_length / 2, arena.pitch_width / 2
    s = arena.half_sign
    far_board = hwid + look["board_distance"]
    end_board = hl + look["board_end_distance"]
    stand_start = far_board + look["stand_gap"]
    end_start = end_board + look["stand_gap"]
    top, slope = look["stand_top"], look["stand_slope"]
    stand_back = stand_start + top / np.tan(slope)
    end_back = end_start + top / np.tan(slope)
    board_h = look["board_height"]
    roof_z = top + look["roof_gap"]
    nothing = np.full(shape, _INF, np.float32)

    def coord(mu, axis):
        # inf distances give inf or nan coordinates, which fail every bound below
        with np.errstate(invalid="ignore"):
            return np.float32(origin[axis]) + mu * dirs[axis]

    def keep(mu, condition):
        with np.errstate(invalid="ignore"):
            return np.where(condition(lambda axis: coord(mu, axis)), mu, np.float32(_INF))

    mu_ground = _plane_hit(origin, dirs, 2, 0.0)
    # Kinds: 0 ground, 1 far boards, 2 end boards, 3 far stand, 4 end stand, 5 roof, 6 back wall, 7 sky.
    candidates = [
        mu_ground,
        keep(_plane_hit(origin, dirs, 0, far_board), lambda p: (p(2) <= board_h) & (np.abs(p(1)) <= end_board)),
        keep(
            _plane_hit(origin, dirs, 1, -s * end_board),
            lambda p: (p(2) <= board_h) & (p(0) <= far_board) & (p(0) > origin[0] - 30),
        ),
        keep(
            _incline_hit(origin, dirs, 0, stand_start, 1.0, slope),
            lambda p: (p(2) >= 0) & (p(2) <= top) & (np.abs(p(1)) <= end_back),
        ),
        keep(
            _incline_hit(origin, dirs, 1, end_start, -s, slope),
            lambda p: (p(2) >= 0) & (p(2) <= top) & (p(0) <= stand_back) & (p(0) > origin[0] - 30),
        )
        if look["end_stand"]
        else nothing,
        keep(
            _plane_hit(origin, dirs, 2, roof_z),
            lambda p: (p(0) >= stand_start - 4.0) & (p(0) <= stand_back + 1.0) & (np.abs(p(1)) <= end_back),
        )
        if look["roof"]
        else nothing,
        keep(
            _plane_hit(origin, dirs, 0, stand_back),
            lambda p: (p(2) >= top) & (p(2) <= roof_z) & (np.abs(p(1)) <= end_back),
        )
        if look["roof"]
        else nothing,
    ]
    kind = np.zeros(shape, np.int64)
    mu = candidates[0]
    for k, candidate in enumerate(candidates[1:], start=1):
        nearer = candidate < mu
        kind[nearer] = k
        mu = np.where(nearer, candidate, mu)
    sky_kind = len(candidates)
    kind[~np.isfinite(mu)] = sky_kind

    image = np.zeros(shape + (3,), dtype=np.float32)
    # Ground: the Jacobian of the ground map (metres per pixel) drives the anti-aliasing. The pitch plane
    # is hit by every ray below the horizon, occluded or not, so the map is smooth where it is needed.
    ground = kind == 0
    horizon = np.minimum(mu_ground, np.float32(1e4))  # finite coordinates for the gradients at the horizon
    gx, gy = coord(horizon, 0), coord(horizon, 1)
    if ground.any():
        jac = np.empty((int(ground.sum()), 2, 2), np.float32)
        jac[:, 0, 0], jac[:, 1, 0] = np.gradient(gx, axis=1)[ground], np.gradient(gy, axis=1)[ground]
        if shape[0] > 1:
            jac[:, 0, 1], jac[:, 1, 1] = np.gradient(gx, axis=0)[ground], np.gradient(gy, axis=0)[ground]
        else:
            jac[:, 0, 1], jac[:, 1, 1] = jac[:, 0, 0], jac[:, 1, 0]
        x, y = gx[ground], gy[ground]
        colour = _ground_colour(arena, x, y, jac)
        if look["shadow"]:
            a = look["shadow_direction"]
            side = np.cos(a) * x + np.sin(a) * y - look["shadow_offset"]
            colour *= (1 - (1 - look["shadow_strength"]) * np.clip(side + 0.5, 0, 1))[:, None]
        image[ground] = colour
    for k, along_axis in ((1, 1), (2, 0)):
        mask = kind == k
        if mask.any():
            image[mask] = _board_colour(arena, coord(mu, along_axis)[mask], coord(mu, 2)[mask])
    for k, along_axis, sign in ((3, 1, 1.0), (4, 0, -s)):
        mask = kind == k
        if mask.any():
            up = coord(mu, 2)[mask] / np.sin(slope)
            colour = _crowd_colour(arena, coord(mu, along_axis)[mask] * sign, up)
            image[mask] = colour * (0.7 if look["roof"] else 1.0)
    image[kind == 5] = look["seat_colour"] * 0.35 + 40
    image[kind == 6] = 35.0
    sky = kind == sky_kind
    if sky.any():
        dx, dy, dz = (d[sky] for d in dirs)
        elevation = np.arcsin(np.clip(dz, -1, 1))
        azimuth = np.arctan2(dy, dx)
        heights = look["skyline_heights"]
        bins = ((azimuth + np.pi) / (2 * np.pi) * len(heights) * 6).astype(np.int64) % len(heights)
        t = np.clip(elevation / np.radians(35.0), 0, 1)[:, None]
        colour = look["sky_horizon"][None] * (1 - t) + look["sky_zenith"][None] * t
        image[sky] = np.where((elevation < heights[bins])[:, None], look["skyline_colour"][None], colour)
    return image


# ----------------------------------------------------------------------------------------------------------
# People: articulated figures made of capsules.

JOINTS = (
    "pelvis", "hip_l", "knee_l", "ankle_l", "toe_l", "hip_r", "knee_r", "ankle_r", "toe_r",
    "chest", "neck", "head", "shoulder_l", "elbow_l", "wrist_l", "shoulder_r", "elbow_r", "wrist_r",
    # points of the surface model, not of the skeleton
    "mid_thigh_l", "mid_thigh_r", "side_l", "side_r", "mid_arm_l", "mid_arm_r", "crown",
)  # fmt: skip
J = {name: i for i, name in enumerate(JOINTS)}
POSE_FIELDS = (
    "hip_l", "hip_r", "knee_l", "knee_r", "abduct_l", "abduct_r", "lean", "twist",
    "arm_l", "arm_r", "arm_out_l", "arm_out_r", "elbow_l", "elbow_r", "lift", "toe_point",
)  # fmt: skip
# Parts (colour slots) of a figure.
SHIRT, SLEEVE, SHORTS, THIGH, SOCKS, BOOTS, SKIN, HAIR = range(8)
NUM_PARTS = 8
# Capsules: (point a, point b, radius / stature, part); a == b is a sphere.
CAPSULES = (
    ("hip_l", "mid_thigh_l", 0.060, SHORTS),
    ("hip_r", "mid_thigh_r", 0.060, SHORTS),
    ("mid_thigh_l", "knee_l", 0.048, THIGH),
    ("mid_thigh_r", "knee_r", 0.048, THIGH),
    ("knee_l", "ankle_l", 0.038, SOCKS),
    ("knee_r", "ankle_r", 0.038, SOCKS),
    ("ankle_l", "toe_l", 0.026, BOOTS),
    ("ankle_r", "toe_r", 0.026, BOOTS),
    ("hip_l", "hip_r", 0.066, SHORTS),
    ("hip_l", "side_l", 0.055, SHIRT),
    ("hip_r", "side_r", 0.055, SHIRT),
    ("pelvis", "neck", 0.062, SHIRT),
    ("neck", "head", 0.030, SKIN),
    ("head", "head", 0.062, SKIN),
    ("crown", "crown", 0.052, HAIR),
    ("shoulder_l", "mid_arm_l", 0.034, SHIRT),
    ("shoulder_r", "mid_arm_r", 0.034, SHIRT),
    ("mid_arm_l", "elbow_l", 0.031, SLEEVE),
    ("mid_arm_r", "elbow_r", 0.031, SLEEVE),
    ("elbow_l", "wrist_l", 0.027, SLEEVE),
    ("elbow_r", "wrist_r", 0.027, SLEEVE),
)
CAPSULE_A = np.array([J[a] for a, _, _, _ in CAPSULES])
CAPSULE_B = np.array([J[b] for _, b, _, _ in CAPSULES])
# The radii above drew bodies 20 % too wide (box width / height 0.47 and visible area / height^2 0.21 against the
# real example scene's 0.38 and 0.166, ../shared/reference/synloc-statistics.md); they are thinned as a whole.
BODY_THINNING = 0.8
CAPSULE_RADIUS = BODY_THINNING * np.array([r for _, _, r, _ in CAPSULES])
CAPSULE_PART = np.array([p for _, _, _, p in CAPSULES])
FOOT_RADIUS = BODY_THINNING * 0.026  # the boots' capsule: the lowest point of a foot


def _vec(x, y, z) -> np.ndarray:
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def _turn(v: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(P, 3) vectors rotated by (P,) angles about z."""
    c, s = np.cos(angle), np.sin(angle)
    return _vec(c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2])


def _limb(flex, out_angle, sign) -> np.ndarray:
    """Unit direction of a limb hanging down, swung forward by ``flex`` and outwards by ``out_angle``."""
    return _vec(np.sin(flex) * np.cos(out_angle), sign * np.sin(out_angle), -np.cos(flex) * np.cos(out_angle))


def figure_joints(stature, pose: dict[str, np.ndarray]) -> np.ndarray:
    """Forward kinematics: (P,) statures (m) and pose angles (rad) -> (P, 25, 3) points in the person frame.

    Person frame: x forward, y left, z up, the lowest point of the feet on z = 0 (plus ``lift`` for a runner
    in flight). The pelvis is the root joint, so its height follows the pose (lower when crouching).
    """
    h = np.asarray(stature, dtype=np.float64)
    hh = h[:, None]
    count = len(h)
    zero = np.zeros(count)
    out = np.zeros((count, len(JOINTS), 3))
    for side, sign in (("l", 1.0), ("r", -1.0)):
        flex, shank_angle = pose[f"hip_{side}"], pose[f"hip_{side}"] - pose[f"knee_{side}"]
        hip = _vec(zero, sign * 0.05 * h, -0.035 * h)
        knee = hip + 0.245 * hh * _limb(flex, pose[f"abduct_{side}"], sign)
        ankle = knee + 0.25 * hh * _limb(shank_angle, pose[f"abduct_{side}"], sign)
        # A trailing foot points its toes down (toe_point = 1: perpendicular to the shank); a planted one is flat.
        foot = np.minimum(shank_angle, 0.0) * pose["toe_point"]
        out[:, J[f"toe_{side}"]] = ankle + 0.13 * hh * _vec(np.cos(foot), zero, np.sin(foot))
        out[:, J[f"hip_{side}"]], out[:, J[f"knee_{side}"]], out[:, J[f"ankle_{side}"]] = hip, knee, ankle
        out[:, J[f"mid_thigh_{side}"]] = (hip + knee) / 2
    lean, twist = pose["lean"], pose["twist"]
    spine = _vec(np.sin(lean), zero, np.cos(lean))
    neck = 0.30 * hh * spine
    out[:, J["chest"]] = 0.17 * hh * spine
    out[:, J["neck"]] = neck
    head_up = _vec(np.sin(0.6 * lean), zero, np.cos(0.6 * lean))
    out[:, J["head"]] = neck + 0.10 * hh * head_up
    out[:, J["crown"]] = neck + 0.12 * hh * head_up - 0.012 * hh * _vec(np.cos(lean), zero, zero)
    for side, sign in (("l", 1.0), ("r", -1.0)):
        lateral = _turn(_vec(zero, sign * np.ones(count), zero), twist)
        shoulder = neck - 0.035 * hh * spine + 0.105 * hh * lateral
        upper = _turn(_limb(pose[f"arm_{side}"], pose[f"arm_out_{side}"], sign), twist)
        fore = _turn(_limb(pose[f"arm_{side}"] + pose[f"elbow_{side}"], pose[f"arm_out_{side}"], sign), twist)
        elbow = shoulder + 0.175 * hh * upper
        out[:, J[f"shoulder_{side}"]], out[:, J[f"elbow_{side}"]] = shoulder, elbow
        out[:, J[f"wrist_{side}"]] = elbow + 0.21 * hh * fore
        out[:, J[f"mid_arm_{side}"]] = shoulder + 0.1 * hh * upper
        out[:, J[f"side_{side}"]] = neck - 0.07 * hh * spine + 0.075 * hh * lateral
    feet = out[:, [J["ankle_l"], J["toe_l"], J["ankle_r"], J["toe_r"]], 2] - FOOT_RADIUS * hh
    out[..., 2] += (pose["lift"] - feet.min(axis=1))[:, None]
    return out


def place_figures(joints: np.ndarray, position_xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(P, K, 3) person-frame points -> world, turned by (P,) headings and moved to (P, 2) positions."""
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    x, y = joints[..., 0], joints[..., 1]
    return np.stack([c * x - s * y + position_xy[:, :1], s * x + c * y + position_xy[:, 1:], joints[..., 2]], -1)


def _camera_frame(camera_matrix, points):
    """(N, 3) world -> (depth (N,), off-axis angle (N,)) for the culling of what the lens cannot image."""
    cam = points @ camera_matrix[:, :3].T + camera_matrix[:, 3]
    depth = camera_handedness(camera_matrix) * cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        angle = np.arctan(np.linalg.norm(cam[:, :2], axis=1) / np.abs(cam[:, 2]))
    return depth, angle


@dataclass
class Drawable:
    """An object to rasterize: capsules (C, 2, 3) world ends, (C,) radii (m), (C, 3) colours, one label."""

    ends: np.ndarray
    radii: np.ndarray
    colours: np.ndarray
    label: int


@dataclass
class Raster:
    """What the rasterizer tells about each drawable: pixel counts and boxes on the supersampled canvas."""

    visible: np.ndarray  # (D,) pixels owned in the label buffer
    total: np.ndarray  # (D,) pixels it would cover alone
    boxes: np.ndarray  # (D, 4) x0, y0, x1, y1 (inclusive) of the owned pixels, -1 when none
    drawn: np.ndarray  # (D,) bool: inside the lens' field (not culled)


def capsule_polygons(a_px, b_px, ra_px, rb_px, arc_points: int = 6) -> np.ndarray:
    """(C, 2) ends and (C,) radii in pixels -> (C, 2 * arc_points, 2) outlines (a half disc at each end)."""
    direction = np.arctan2(b_px[:, 1] - a_px[:, 1], b_px[:, 0] - a_px[:, 0])
    t = np.linspace(0.0, np.pi, arc_points)
    angles_a = direction[:, None] + np.pi / 2 + t[None]
    angles_b = direction[:, None] - np.pi / 2 + t[None]
    pa = a_px[:, None] + ra_px[:, None, None] * np.stack([np.cos(angles_a), np.sin(angles_a)], -1)
    pb = b_px[:, None] + rb_px[:, None, None] * np.stack([np.cos(angles_b), np.sin(angles_b)], -1)
    return np.concatenate([pa, pb], axis=1)


def rasterize(
    canvas: np.ndarray,
    labels: np.ndarray,
    camera_matrix: np.ndarray,
    dist_poly: np.ndarray,
    drawables: list[Drawable],
    max_angle: float = np.radians(80.0),
) -> Raster:
    """Draw the drawables back to front on ``canvas`` (H, W, 3) uint8 and their labels on ``labels`` (H, W).

    Capsules are projected through the lens (ends and radii), filled anti-aliased on the canvas and hard on
    the label buffer; an object is drawn whole or not at all: anything with a point behind the camera or
    more than ``max_angle`` off its axis is outside the field the lens polynomial describes (and far
    outside the frame), so it is culled.
    """
    height, width = labels.shape
    count = len(drawables)
    result = Raster(
        visible=np.zeros(count, np.int64),
        total=np.zeros(count, np.int64),
        boxes=np.full((count, 4), -1, np.int64),
        drawn=np.zeros(count, bool),
    )
    if not count:
        return result
    sizes = [len(d.radii) for d in drawables]
    ends = np.concatenate([d.ends for d in drawables])  # (C, 2, 3)
    radii = np.concatenate([d.radii for d in drawables])
    owner = np.repeat(np.arange(count), sizes)
    depth, angle = _camera_frame(camera_matrix, ends.reshape(-1, 3))
    bad = ((depth < 0.2) | ~(angle < max_angle)).reshape(-1, 2).any(1)
    culled = np.zeros(count, bool)
    np.logical_or.at(culled, owner, bad)
    side = camera_matrix[0, :3] / np.linalg.norm(camera_matrix[0, :3])  # perpendicular to the view
    flat = ends.reshape(-1, 3)
    offsets = flat + np.repeat(radii, 2)[:, None] * side
    safe = ~np.repeat(culled[owner], 2)
    pix = np.zeros((len(flat), 2))
    rim = np.zeros((len(flat), 2))
    if safe.any():
        both = project_to_image(camera_matrix, dist_poly, np.concatenate([flat[safe], offsets[safe]]), width, height)
        pix[safe], rim[safe] = both[: safe.sum()], both[safe.sum() :]
    radius_px = np.linalg.norm(rim - pix, axis=1).reshape(-1, 2)
    pix = pix.reshape(-1, 2, 2)
    polygons = capsule_polygons(pix[:, 0], pix[:, 1], radius_px[:, 0], radius_px[:, 1])
    fixed = np.round(polygons * (1 << SUBPIXEL_BITS)).astype(np.int32)
    # A lit stripe on the side facing the sky (image up-left) gives the capsules volume where they are
    # wide enough to show it.
    lit = radius_px.min(axis=1) >= 1.5
    toward = np.array([-0.35, -0.6])
    highlights = capsule_polygons(
        pix[:, 0] + toward * radius_px[:, :1],
        pix[:, 1] + toward * radius_px[:, 1:],
        0.5 * radius_px[:, 0],
        0.5 * radius_px[:, 1],
    )
    highlights = np.round(highlights * (1 << SUBPIXEL_BITS)).astype(np.int32)
    capsule_depth = depth.reshape(-1, 2).mean(1)
    starts = np.concatenate([[0], np.cumsum(sizes)])
    object_depth = np.array([capsule_depth[starts[i] : starts[i + 1]].max() for i in range(count)])
    lo = np.floor(polygons.min(axis=1)).astype(np.int64)
    hi = np.ceil(polygons.max(axis=1)).astype(np.int64)
    for i in np.argsort(-object_depth, kind="stable"):
        if culled[i]:
            continue
        d = drawables[i]
        first, last = starts[i], starts[i + 1]
        x0, y0 = np.maximum(lo[first:last].min(0), 0)
        x1, y1 = np.minimum(hi[first:last].max(0), [width - 1, height - 1])
        result.drawn[i] = True
        if x1 < x0 or y1 < y0:
            continue  # projects outside the frame
        order = first + np.argsort(-capsule_depth[first:last], kind="stable")
        for c in order:
            colour = tuple(float(v) for v in d.colours[c - first])
            cv2.fillConvexPoly(canvas, fixed[c], colour, lineType=cv2.LINE_AA, shift=SUBPIXEL_BITS)
            if lit[c]:
                bright = tuple(min(255.0, 1.15 * v + 10) for v in colour)
                cv2.fillConvexPoly(canvas, highlights[c], bright, lineType=cv2.LINE_AA, shift=SUBPIXEL_BITS)
            cv2.fillConvexPoly(labels, fixed[c], d.label, lineType=cv2.LINE_8, shift=SUBPIXEL_BITS)
        # Its own footprint, alone, for the visible share (unclipped by the other objects).
        gx0, gy0 = lo[first:last].min(0)
        gx1, gy1 = hi[first:last].max(0)
        alone = np.zeros((gy1 - gy0 + 1, gx1 - gx0 + 1), np.uint8)
        shift = np.array([gx0, gy0], np.int32) << SUBPIXEL_BITS
        for c in range(first, last):
            cv2.fillConvexPoly(alone, fixed[c] - shift, 1, lineType=cv2.LINE_8, shift=SUBPIXEL_BITS)
        result.total[i] = int(alone.sum())
    for i in range(count):
        if not result.drawn[i]:
            continue
        first, last = starts[i], starts[i + 1]
        x0, y0 = np.maximum(lo[first:last].min(0), 0)
        x1, y1 = np.minimum(hi[first:last].max(0), [width - 1, height - 1])
        if x1 < x0 or y1 < y0:
            continue
        own = labels[y0 : y1 + 1, x0 : x1 + 1] == drawables[i].label
        visible = int(own.sum())
        result.visible[i] = visible
        if visible:
            rows, cols = np.flatnonzero(own.any(1)), np.flatnonzero(own.any(0))
            result.boxes[i] = [x0 + cols[0], y0 + rows[0], x0 + cols[-1], y0 + rows[-1]]
    return result


def draw_ground_shadows(
    canvas: np.ndarray,
    camera_matrix: np.ndarray,
    dist_poly: np.ndarray,
    centres: np.ndarray,
    lengths: np.ndarray,
    direction: float,
    strength: float,
    points: int = 14,
) -> None:
    """Darken ``canvas`` in place under soft elliptic shadows cast on the pitch from (N, 2) foot positions.

    The ellipses are laid on z = 0 in world coordinates (0.35 m wide, ``lengths`` long, pointing along
    ``direction``), so they foreshorten and bend through the lens like the pitch.
    """
    if not len(centres):
        return
    height, width = canvas.shape[:2]
    t = np.linspace(0, 2 * np.pi, points, endpoint=False)
    along = np.array([np.cos(direction), np.sin(direction)])
    across = np.array([-along[1], along[0]])
    half = lengths[:, None] / 2
    ring = (
        centres[:, None] + (half * (1 + np.cos(t))[None])[..., None] * along + (0.2 * np.sin(t))[None, :, None] * across
    )
    ground = np.concatenate([ring.reshape(-1, 2), np.zeros((ring.size // 2, 1))], axis=1)
    depth, angle = _camera_frame(camera_matrix, ground)
    ok = ((depth > 0.2) & (angle < np.radians(80.0))).reshape(len(centres), points).all(1)
    if not ok.any():
        return
    pixels = project_to_image(camera_matrix, dist_poly, ground, width, height).reshape(len(centres), points, 2)
    blur = max(1.0, width / 1500)
    pad = int(np.ceil(3 * blur)) + 1
    for polygon in pixels[ok]:
        # One small region per shadow: overlapping shadows darken twice, as two real ones nearly do.
        lo = np.maximum(np.floor(polygon.min(0)).astype(int) - pad, 0)
        hi = np.minimum(np.ceil(polygon.max(0)).astype(int) + pad, [width - 1, height - 1])
        if (hi < lo).any():
            continue
        mask = np.zeros((hi[1] - lo[1] + 1, hi[0] - lo[0] + 1), np.uint8)
        fixed = np.round((polygon - lo) * (1 << SUBPIXEL_BITS)).astype(np.int32)
        cv2.fillConvexPoly(mask, fixed, 255, lineType=cv2.LINE_AA, shift=SUBPIXEL_BITS)
        mask = cv2.GaussianBlur(mask, (0, 0), sigmaX=blur)
        region = canvas[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1]
        factor = 1.0 - strength * mask.astype(np.float32)[..., None] / 255.0
        region[:] = (region * factor).astype(np.uint8)
