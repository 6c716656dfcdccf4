"""synloc_exp.geometry against the SynLoc devkit (golden values and sskit itself), the real example scene,
round-trip properties, and the flags of rays that miss the pitch."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from synloc_exp.data.synthetic.arenas import EXAMPLE_LENS
from synloc_exp.geometry import (
    camera_depth,
    camera_from_lens,
    camera_handedness,
    camera_position,
    distort,
    normalize_pixels,
    project_to_image,
    ray_cast_to_ground,
    undistort,
    unnormalize_pixels,
)

GOLDEN = json.loads((Path(__file__).resolve().parent / "fixtures" / "geometry" / "devkit_cases.json").read_text())
CASES = GOLDEN["cases"]
W, H = 3840, 2160
# Normalized radius of a 16:9 frame's corner: the lens field the images actually use.
CORNER = float(np.hypot(0.5, 0.5 * 9 / 16))


def look_at_camera(position, target, roll: float = 0.0, handedness: int = 1) -> np.ndarray:
    """3x4 [R | t] from ``position`` towards ``target`` (z up). OpenCV style (x right, y down, z forward,
    det R = +1) for ``handedness=1``; times -1 for Blender's (looks along -z, det R = -1)."""
    position = np.asarray(position, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    rotation = np.stack([right, down, forward])
    return handedness * np.hstack([rotation, (-rotation @ position)[:, None]])


def random_camera(rng: np.random.Generator, handedness: int):
    position = np.array([rng.uniform(-50, 50), rng.uniform(-75, -45), rng.uniform(4, 35)])
    target = np.array([rng.uniform(-25, 25), rng.uniform(-15, 25), 0.0])
    return look_at_camera(position, target, rng.uniform(-0.15, 0.15), handedness), target


# The helpers below compute handedness, depth and centre themselves, not with the functions under test.


def _sign_det(camera) -> float:
    return float(np.sign(np.linalg.det(np.asarray(camera)[:, :3])))


def _centre(camera) -> np.ndarray:
    return -np.linalg.solve(camera[:, :3], camera[:, 3])


def points_in_view(camera, points, max_angle: float = 0.55) -> np.ndarray:
    """The points in front of the camera and within ``max_angle`` rad of its optical axis."""
    cam = points @ camera[:, :3].T + camera[:, 3]
    depth = _sign_det(camera) * cam[:, 2]
    angle = np.arccos(np.clip(depth / np.linalg.norm(cam, axis=1), -1, 1))
    return points[(depth > 0) & (angle < max_angle)]


def f_theta(k: float):
    """An equidistant lens r = k * angle as 9-coefficient polynomials that are exact inverses."""
    return np.r_[np.zeros(7), k, 0.0], np.r_[np.zeros(7), 1 / k, 0.0]


# --- pixel normalization --------------------------------------------------------------------------------


def test_normalization_divides_both_axes_by_the_width():
    uv = np.array([[(W - 1) / 2, (H - 1) / 2], [W - 1, (H - 1) / 2], [(W - 1) / 2, H - 1], [0, 0]])
    n = normalize_pixels(uv, W, H)
    expected = [[0, 0], [(W - 1) / 2 / W, 0], [0, (H - 1) / 2 / W], [-(W - 1) / 2 / W, -(H - 1) / 2 / W]]
    np.testing.assert_allclose(n, expected, atol=1e-15)
    np.testing.assert_allclose(unnormalize_pixels(n, W, H), uv, atol=1e-9)


def test_one_camera_serves_every_resolution():
    camera, target = random_camera(np.random.default_rng(3), -1)
    matrix, dist, undist = camera_from_lens(camera, EXAMPLE_LENS)
    ground = points_in_view(matrix, target + np.random.default_rng(4).uniform([-10, -10, 0], [10, 10, 0], (50, 3)))
    full = project_to_image(matrix, dist, ground, W, H)
    half = project_to_image(matrix, dist, ground, W / 2, H / 2)
    # Pixel centres: u_half = (u_full + 0.5) / 2 - 0.5.
    np.testing.assert_allclose(half, (full + 0.5) / 2 - 0.5, atol=1e-9)
    xy, valid = ray_cast_to_ground(matrix, undist, half, W / 2, H / 2)
    assert valid.all()
    np.testing.assert_allclose(xy, ground[:, :2], atol=5e-3)


def test_shapes_are_checked():
    camera = look_at_camera([0, -50, 10], [0, 0, 0])
    with pytest.raises(ValueError, match="3x4"):
        project_to_image(camera[:, :3], np.zeros(9), np.zeros((2, 3)), W, H)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        project_to_image(camera, np.zeros(9), np.zeros((2, 4)), W, H)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        ray_cast_to_ground(camera, np.zeros(9), np.zeros((2, 3)), W, H)
    four = np.vstack([camera, [0, 0, 0, 1]])
    np.testing.assert_array_equal(camera_from_lens(four, EXAMPLE_LENS)[0], camera)


@pytest.mark.parametrize("handedness", [-1, 1])
def test_camera_position_and_depth(handedness):
    camera = look_at_camera([3.0, -55.0, 12.0], [1.0, 5.0, 0.0], roll=0.1, handedness=handedness)
    np.testing.assert_allclose(camera_position(camera), [3.0, -55.0, 12.0], atol=1e-12)
    ahead, behind = [[1.0, 5.0, 0.0]], [[5.0, -115.0, 24.0]]
    assert camera_depth(camera, ahead)[0] == pytest.approx(np.linalg.norm([-2.0, 60.0, -12.0]))
    assert camera_depth(camera, behind)[0] < 0


def test_camera_from_lens_names_missing_fields():
    with pytest.raises(ValueError, match="sensor_width"):
        camera_from_lens(np.eye(4), {"dist_poly": [0, -1], "pixel_width": 1})


# --- golden values from the devkit (tools/make_geometry_fixtures.py) -------------------------------------


def _case_id(case):
    return f"det{case['handedness']:+d}-{case['width']}"


def test_golden_cases_cover_both_handednesses_and_horizon():
    assert {c["handedness"] for c in CASES} == {-1, 1}
    assert any(not all(c["in_front"]) for c in CASES), "no golden pixel above the horizon"


@pytest.mark.parametrize("case", CASES, ids=_case_id)
def test_camera_from_lens_matches_golden(case):
    matrix, dist, undist = camera_from_lens(np.asarray(case["camera4"]), case["lens"])
    assert matrix.shape == (3, 4) and dist.shape == (9,) and undist.shape == (9,)
    np.testing.assert_allclose(matrix, case["camera_matrix"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(dist, case["dist_poly"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(undist, case["undist_poly"], rtol=0, atol=1e-9)
    assert camera_handedness(matrix) == case["handedness"]


@pytest.mark.parametrize("case", CASES, ids=_case_id)
def test_project_to_image_matches_golden(case):
    pixels = project_to_image(case["camera_matrix"], case["dist_poly"], case["world"], case["width"], case["height"])
    assert pixels.dtype == np.float64
    np.testing.assert_allclose(pixels, case["pixels"], rtol=0, atol=1e-4)


@pytest.mark.parametrize("case", CASES, ids=_case_id)
def test_ray_cast_to_ground_matches_golden(case):
    xy, valid = ray_cast_to_ground(
        case["camera_matrix"], case["undist_poly"], case["query_pixels"], case["width"], case["height"]
    )
    in_front = np.asarray(case["in_front"])
    np.testing.assert_array_equal(valid, in_front)
    np.testing.assert_allclose(xy[in_front], np.asarray(case["ground_xy"])[in_front], rtol=0, atol=1e-6)
    assert np.isnan(xy[~in_front]).all()


# --- the devkit itself, on fresh random cameras ---------------------------------------------------------


def _torch(*arrays):
    import torch

    return [torch.as_tensor(np.asarray(a, dtype=np.float64)) for a in arrays]


@pytest.mark.devkit
@pytest.mark.parametrize("handedness", [-1, 1])
@pytest.mark.parametrize("seed", range(4))
def test_against_devkit_random_cameras(sskit, seed, handedness):
    rng = np.random.default_rng(100 + seed)
    camera4, target = random_camera(rng, handedness)
    lens = EXAMPLE_LENS | {"dist_poly": [c * rng.uniform(0.85, 1.2) for c in EXAMPLE_LENS["dist_poly"]]}
    matrix, dist, undist = camera_from_lens(np.vstack([camera4, [0, 0, 0, 1]]), lens)
    ref_matrix, ref_dist, ref_undist = sskit.make_camera(np.vstack([camera4, [0, 0, 0, 1]]), lens)
    np.testing.assert_allclose(matrix, ref_matrix.numpy(), atol=1e-12)
    np.testing.assert_allclose(dist, ref_dist.numpy(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(undist, ref_undist.numpy(), rtol=0, atol=1e-9)

    world = points_in_view(matrix, target + rng.uniform([-20, -20, 0], [20, 20, 2.5], (400, 3)))
    assert len(world) > 50
    ref = sskit.unnormalize(sskit.world_to_image(*_torch(matrix, dist, world)), (3, H, W)).numpy()
    np.testing.assert_allclose(project_to_image(matrix, dist, world, W, H), ref, rtol=0, atol=1e-4)

    # Ground pixels of points in view: every ray is valid, whatever the sign of det R.
    ground = world * [1, 1, 0]
    pixels = project_to_image(matrix, dist, points_in_view(matrix, ground), W, H)
    xy, valid = ray_cast_to_ground(matrix, undist, pixels, W, H)
    assert valid.all()
    ref_xy = sskit.image_to_ground(*_torch(matrix, undist, normalize_pixels(pixels, W, H))).numpy()
    np.testing.assert_allclose(xy, ref_xy[:, :2], rtol=0, atol=1e-6)
    np.testing.assert_allclose(camera_position(matrix), sskit.camera_position(*_torch(matrix))[:, 0].numpy())


@pytest.mark.devkit
def test_camera_from_lens_matches_load_camera(sskit, example_dir):
    matrix, dist, undist = camera_from_lens(
        np.load(example_dir / "camera_matrix.npy"), json.loads((example_dir / "lens.json").read_text())
    )
    ref_matrix, ref_dist, ref_undist = sskit.load_camera(example_dir)
    np.testing.assert_allclose(matrix, ref_matrix.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(dist, ref_dist.numpy(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(undist, ref_undist.numpy(), rtol=0, atol=1e-9)


# --- the real example scene -----------------------------------------------------------------------------


def _example(example_dir):
    objects = json.loads((example_dir / "objects.json").read_text())
    humans = [obj for _, obj in sorted(objects.items()) if obj.get("class") == "human"]
    calibration = camera_from_lens(
        np.load(example_dir / "camera_matrix.npy"), json.loads((example_dir / "lens.json").read_text())
    )
    pelvis = np.array([h["keypoints"]["pelvis"] for h in humans])
    pelvis_img = np.array([h["keypoints"]["pelvis_img"] for h in humans])
    return calibration, pelvis, pelvis_img


def test_example_pelvis_projects_onto_pelvis_img(example_dir):
    (matrix, dist, _), pelvis, pelvis_img = _example(example_dir)
    assert len(pelvis) == 25
    assert camera_handedness(matrix) == -1, "the release's cameras are Blender-style"
    error = np.linalg.norm(project_to_image(matrix, dist, pelvis, W, H) - pelvis_img, axis=1)
    assert error.max() < 1.0, f"worst pelvis reprojection {error.max():.3f} px"


def test_example_ground_round_trip(example_dir):
    (matrix, dist, undist), pelvis, _ = _example(example_dir)
    ground_pixels = project_to_image(matrix, dist, pelvis * [1, 1, 0], W, H)
    xy, valid = ray_cast_to_ground(matrix, undist, ground_pixels, W, H)
    assert valid.all(), "a det(R) = -1 camera must not flag rays that hit the pitch"
    error = np.linalg.norm(xy - pelvis[:, :2], axis=1)
    assert error.max() < 5e-3, f"worst ground round trip {error.max() * 1000:.2f} mm"


def test_example_sky_pixel_is_flagged(example_dir):
    (matrix, dist, undist), pelvis, _ = _example(example_dir)
    centre = _centre(matrix)
    # A point 2 m above the camera, 100 m towards the players: seen just above the horizon.
    towards = pelvis.mean(0) - centre
    towards[2] = 0
    sky = centre + 100 * towards / np.linalg.norm(towards) + [0, 0, 2]
    pixel = project_to_image(matrix, dist, sky[None], W, H)
    assert (0 <= pixel[0, 0] < W) and (0 <= pixel[0, 1] < H), "the test point should be inside the frame"
    xy, valid = ray_cast_to_ground(matrix, undist, pixel, W, H)
    assert not valid[0] and np.isnan(xy).all()


# --- rays that miss the pitch ---------------------------------------------------------------------------


@pytest.mark.parametrize("handedness", [-1, 1])
def test_rays_above_the_horizon_are_flagged(handedness):
    camera = look_at_camera([0.0, -60.0, 15.0], [0.0, 0.0, 0.0], handedness=handedness)
    dist, undist = f_theta(0.6)
    centre = _centre(camera)
    forward = np.array([0.0, 1.0, 0.0])
    below = [centre + d * forward + [x, 0, -centre[2]] for d in (30, 60, 90) for x in (-10, 0, 10)]
    above = [centre + d * forward + [x, 0, dz] for d in (30, 60, 90) for x in (-10, 0, 10) for dz in (1, 5)]
    pixels = project_to_image(camera, dist, np.array(below + above), W, H)
    xy, valid = ray_cast_to_ground(camera, undist, pixels, W, H)
    np.testing.assert_array_equal(valid, [True] * len(below) + [False] * len(above))
    np.testing.assert_allclose(xy[: len(below)], np.array(below)[:, :2], atol=1e-6)
    assert np.isnan(xy[len(below) :]).all()


@pytest.mark.devkit
def test_devkit_returns_a_point_behind_the_camera_for_sky_pixels(sskit):
    """Why the flag matters: the plain homography gives a finite 'position' for a sky pixel."""
    camera = look_at_camera([0.0, -60.0, 15.0], [0.0, 0.0, 0.0], handedness=-1)
    dist, undist = f_theta(0.6)
    pixel = project_to_image(camera, dist, np.array([[0.0, 0.0, 25.0]]), W, H)
    ref = sskit.image_to_ground(*_torch(camera, undist, normalize_pixels(pixel, W, H))).numpy()
    assert np.isfinite(ref).all() and ref[0, 1] < -60, "the devkit's hit should lie behind the camera"
    assert not ray_cast_to_ground(camera, undist, pixel, W, H)[1][0]


def test_rays_beyond_the_lens_field_are_flagged():
    camera = look_at_camera([0.0, -60.0, 15.0], [0.0, 0.0, 0.0], handedness=-1)
    # The example lens' fit turns radii far outside the frame into angles past 90 degrees.
    _, _, undist = camera_from_lens(np.vstack([camera, [0, 0, 0, 1]]), EXAMPLE_LENS)
    pixels = unnormalize_pixels(np.array([[0.0, 1.4], [1.45, 0.0]]), W, H)
    assert (np.polyval(undist, 1.4) >= np.pi / 2) and (np.polyval(undist, 1.45) >= np.pi / 2)
    xy, valid = ray_cast_to_ground(camera, undist, pixels, W, H)
    assert not valid.any() and np.isnan(xy).all()


def test_det_minus_one_camera_agrees_with_its_opencv_twin():
    opencv, target = random_camera(np.random.default_rng(9), 1)
    blender = -opencv
    assert camera_handedness(opencv) == 1 and camera_handedness(blender) == -1
    dist, undist = f_theta(0.55)
    world = points_in_view(opencv, target + np.random.default_rng(10).uniform([-15, -15, 0], [15, 15, 2], (200, 3)))
    np.testing.assert_allclose(
        project_to_image(blender, dist, world, W, H), project_to_image(opencv, dist, world, W, H)
    )
    np.testing.assert_allclose(camera_depth(blender, world), camera_depth(opencv, world))
    assert (camera_depth(blender, world) > 0).all()
    pixels = project_to_image(opencv, dist, world * [1, 1, 0], W, H)
    xy_b, valid_b = ray_cast_to_ground(blender, undist, pixels, W, H)
    xy_o, valid_o = ray_cast_to_ground(opencv, undist, pixels, W, H)
    np.testing.assert_array_equal(valid_b, valid_o)
    assert valid_b.mean() > 0.9, "a det(R) = -1 camera flags rays that hit the pitch"
    np.testing.assert_allclose(xy_b[valid_b], xy_o[valid_o])


# --- properties -----------------------------------------------------------------------------------------

cameras = st.builds(
    lambda x, y, z, tx, ty, roll, hand: look_at_camera([x, y, z], [tx, ty, 0.0], roll, hand),
    st.floats(-50, 50),
    st.floats(-75, -45),
    st.floats(4, 35),
    st.floats(-25, 25),
    st.floats(-15, 25),
    st.floats(-0.3, 0.3),
    st.sampled_from([-1, 1]),
)
ground_offsets = st.lists(st.tuples(st.floats(-30, 30), st.floats(-30, 30)), min_size=1, max_size=20)


def _ground_points(camera, offsets):
    """Ground points around the spot 40 m ahead of the camera, kept where they are well inside the view."""
    forward = _sign_det(camera) * camera[2, :3] * [1, 1, 0]
    base = _centre(camera) * [1, 1, 0] + 40 * forward / np.linalg.norm(forward)
    return points_in_view(camera, base + np.array([[dx, dy, 0.0] for dx, dy in offsets]))


@settings(max_examples=60, deadline=None)
@given(camera=cameras, offsets=ground_offsets, k=st.floats(0.4, 0.9))
def test_property_project_then_ray_cast_returns_ground_points(camera, offsets, k):
    ground = _ground_points(camera, offsets)
    assume(len(ground))
    dist, undist = f_theta(k)
    xy, valid = ray_cast_to_ground(camera, undist, project_to_image(camera, dist, ground, W, H), W, H)
    assert valid.all()
    np.testing.assert_allclose(xy, ground[:, :2], rtol=0, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(camera=cameras, offsets=ground_offsets, scale=st.floats(0.85, 1.2))
def test_property_round_trip_with_fitted_lens(camera, offsets, scale):
    ground = _ground_points(camera, offsets)
    assume(len(ground))
    lens = EXAMPLE_LENS | {"dist_poly": [c * scale for c in EXAMPLE_LENS["dist_poly"]]}
    matrix, dist, undist = camera_from_lens(np.vstack([camera, [0, 0, 0, 1]]), lens)
    xy, valid = ray_cast_to_ground(matrix, undist, project_to_image(matrix, dist, ground, W, H), W, H)
    assert valid.all()
    # The two fitted polynomials are inverse to ~1e-4 rad; the error grows with distance.
    distance = np.linalg.norm(ground - _centre(matrix), axis=1)
    assert (np.linalg.norm(xy - ground[:, :2], axis=1) <= 1e-3 * distance).all()


# Radii inside (0, 1e-12) are left out: there the devkit's clamp of 0 / 0 (which ours copies) scales by
# 1 / 1e-12 instead of 1 / r, a 4e-9 px wide ring around the exact centre.
radii = st.lists(
    st.tuples(st.one_of(st.just(0.0), st.floats(1e-9, CORNER)), st.floats(0, 2 * np.pi)), min_size=1, max_size=30
)


@settings(max_examples=60, deadline=None)
@given(polar=radii, scale=st.floats(0.85, 1.2))
def test_property_distort_undistort_inverse_within_the_lens_field(polar, scale):
    lens = EXAMPLE_LENS | {"dist_poly": [c * scale for c in EXAMPLE_LENS["dist_poly"]]}
    _, dist, undist = camera_from_lens(np.eye(4), lens)
    r, phi = np.array(polar).T
    normalized = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
    undistorted = undistort(undist, normalized)
    np.testing.assert_allclose(distort(dist, undistorted), normalized, rtol=0, atol=1e-4)
    # The other way round only away from the axis: the fitted polynomials have small constant terms, so
    # within ~1e-3 (undistorted units, 0.05 degrees) of the axis a point may come back mirrored through it.
    away = np.linalg.norm(undistorted, axis=1) > 0.05
    back = undistort(undist, distort(dist, undistorted[away]))
    np.testing.assert_allclose(back, undistorted[away], rtol=1e-4, atol=1e-5)
    # Radial: directions are kept, radii grow monotonically.
    keep = r > 1e-6
    np.testing.assert_allclose(
        np.arctan2(undistorted[keep, 1], undistorted[keep, 0]), np.arctan2(normalized[keep, 1], normalized[keep, 0])
    )


@settings(max_examples=40, deadline=None)
@given(polar=radii, k=st.floats(0.4, 0.9))
def test_property_f_theta_is_exact(polar, k):
    dist, undist = f_theta(k)
    r, phi = np.array(polar).T
    normalized = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
    undistorted = undistort(undist, normalized)
    np.testing.assert_allclose(np.linalg.norm(undistorted, axis=1), np.tan(r / k), rtol=1e-12, atol=1e-11)
    np.testing.assert_allclose(distort(dist, undistorted), normalized, rtol=0, atol=1e-12)


def test_optical_axis_maps_to_itself():
    _, dist, undist = camera_from_lens(np.eye(4), EXAMPLE_LENS)
    np.testing.assert_array_equal(distort(dist, np.zeros((1, 2))), [[0.0, 0.0]])
    np.testing.assert_array_equal(undistort(undist, np.zeros((1, 2))), [[0.0, 0.0]])
