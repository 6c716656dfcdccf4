"""The SynLoc camera model: world <-> pixels, and ray casting of image points onto the pitch.

A base-layer module: pure functions on arrays, importing no other module of the package.

Conventions follow the SynLoc devkit (``sskit``):

- pixels (u, v) are normalized as ``n = ((u, v) - ((w - 1) / 2, (h - 1) / 2)) / w``, dividing both axes by
  the width, so one camera serves every resolution of the same frame;
- ``camera_matrix`` is a 3x4 pure ``[R | t]`` (no intrinsics); undistorted points are ``P @ [X, Y, Z, 1]``
  divided by the third coordinate;
- lens distortion is radial: ``r' = polyval(dist_poly, arctan(r))`` (distort) and
  ``r = tan(polyval(undist_poly, r'))`` (undistort), polynomials with the highest power first;
- the release's matrices have ``det(R) = -1`` (Blender's camera looks along -z), so a point is in front of
  the camera when ``sign(det R) * z_cam > 0``.

Everything here is float64 numpy in and out, vectorized over points; shapes are in the docstrings.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

_EPS = 1e-12
POLY_DEGREE = 8


def _as_camera(camera_matrix) -> np.ndarray:
    camera = np.asarray(camera_matrix, dtype=np.float64)
    if camera.shape == (4, 4):
        camera = camera[:3]
    if camera.shape != (3, 4):
        raise ValueError(f"camera_matrix must be 3x4 (or 4x4), got shape {camera.shape}")
    return camera


def _as_points(points, dim: int, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}), got {arr.shape}")
    return arr


def normalize_pixels(pixels_uv, width: float, height: float) -> np.ndarray:
    """(N, 2) pixels -> (N, 2) width-normalized coordinates centred on the image centre."""
    uv = _as_points(pixels_uv, 2, "pixels_uv")
    return (uv - np.array([(width - 1) / 2, (height - 1) / 2])) / width


def unnormalize_pixels(normalized, width: float, height: float) -> np.ndarray:
    """Inverse of :func:`normalize_pixels`: (N, 2) -> (N, 2) pixels."""
    n = _as_points(normalized, 2, "normalized")
    return n * width + np.array([(width - 1) / 2, (height - 1) / 2])


def _rescale(points: np.ndarray, r_in: np.ndarray, r_out: np.ndarray) -> np.ndarray:
    # The clamp keeps the optical axis (r_in == 0) fixed instead of 0 / 0, exactly as the devkit does.
    return points * (r_out / np.maximum(r_in, _EPS))[:, None]


def distort(dist_poly, undistorted) -> np.ndarray:
    """(N, 2) undistorted (pinhole) coordinates -> (N, 2) normalized image coordinates."""
    p = _as_points(undistorted, 2, "undistorted")
    r = np.linalg.norm(p, axis=1)
    return _rescale(p, r, np.polyval(np.asarray(dist_poly, dtype=np.float64), np.arctan(r)))


def undistort(undist_poly, normalized) -> np.ndarray:
    """(N, 2) normalized image coordinates -> (N, 2) undistorted (pinhole) coordinates."""
    n = _as_points(normalized, 2, "normalized")
    r_img = np.linalg.norm(n, axis=1)
    angle = np.polyval(np.asarray(undist_poly, dtype=np.float64), r_img)
    return _rescale(n, r_img, np.tan(angle))


def camera_handedness(camera_matrix) -> float:
    """sign(det R): +1 for OpenCV-style cameras, -1 for the release's Blender-style ones."""
    return float(np.sign(np.linalg.det(_as_camera(camera_matrix)[:, :3])))


def camera_depth(camera_matrix, points_xyz) -> np.ndarray:
    """(N, 3) world points -> (N,) signed depth along the viewing direction (> 0 in front of the camera)."""
    camera = _as_camera(camera_matrix)
    pts = _as_points(points_xyz, 3, "points_xyz")
    return camera_handedness(camera) * (pts @ camera[2, :3] + camera[2, 3])


def camera_position(camera_matrix) -> np.ndarray:
    """(3,) world position of the camera centre, ``-R^-1 t``."""
    camera = _as_camera(camera_matrix)
    return -np.linalg.solve(camera[:, :3], camera[:, 3])


def camera_from_lens(camera_matrix, lens: Mapping, poly_dim: int = POLY_DEGREE):
    """A raw scene's camera (``camera_matrix.npy`` 4x4 and ``lens.json``) -> the release's calibration.

    Returns ``(camera_matrix (3, 4), dist_poly (poly_dim + 1,), undist_poly (poly_dim + 1,))``, fitted as
    ``sskit.make_camera`` does: radii 0..1.5 (sensor widths) are mapped to viewing angles with the lens
    polynomial (degrees from millimetres, negated), angles outside [0, 1.5) rad are dropped, and both
    directions are least-squares polynomials of degree ``poly_dim``.
    """
    for field in ("dist_poly", "sensor_width", "pixel_width"):
        if field not in lens:
            raise ValueError(f"lens is missing the field {field!r}")
    camera = _as_camera(camera_matrix)
    coefficients = np.asarray(lens["dist_poly"], dtype=np.float64)
    radius = np.linspace(0, 1.5, 200)
    sensor_mm = radius * float(lens["sensor_width"]) * float(lens["pixel_width"])
    # lens.json stores the angle in degrees with the lowest power first and a negative sign.
    angle = -np.polynomial.polynomial.polyval(sensor_mm, coefficients) / 180 * np.pi
    keep = (angle >= 0) & (angle < 1.5)
    if keep.sum() <= poly_dim:
        raise ValueError("lens polynomial gives too few angles in [0, 1.5) rad to fit the camera")
    dist_poly = np.polyfit(angle[keep], radius[keep], poly_dim)
    undist_poly = np.polyfit(radius[keep], angle[keep], poly_dim)
    return camera.copy(), dist_poly, undist_poly


def project_to_image(camera_matrix, dist_poly, points_xyz, width: float, height: float) -> np.ndarray:
    """(N, 3) world points in metres -> (N, 2) pixels of a ``width`` x ``height`` frame.

    Points behind the camera project to meaningless pixels; use :func:`camera_depth` to tell them apart.
    """
    camera = _as_camera(camera_matrix)
    pts = _as_points(points_xyz, 3, "points_xyz")
    cam = pts @ camera[:, :3].T + camera[:, 3]
    undistorted = cam[:, :2] / cam[:, 2:3]
    return unnormalize_pixels(distort(dist_poly, undistorted), width, height)


def ray_cast_to_ground(camera_matrix, undist_poly, pixels_uv, width: float, height: float):
    """Intersect the viewing rays of (N, 2) pixels with the pitch plane Z = 0.

    Returns ``(xy (N, 2), valid (N,))``. ``valid`` is False where the ray does not meet the plane in front
    of the camera (a pixel above the horizon, or a radius beyond the lens' field of view); ``xy`` is NaN
    there. The plane is reached through the homography of columns 0, 1, 3 of the camera matrix; its third
    homogeneous coordinate ``w`` gives the depth of the hit point as ``1 / w``. The arithmetic runs on
    contiguous 1-D coordinate arrays (on (N, 2) rows numpy's strided reductions are several times slower),
    in place.
    """
    camera = _as_camera(camera_matrix)
    uv = _as_points(pixels_uv, 2, "pixels_uv")
    # In-place arithmetic on 1-D arrays: each step is one pass over memory, with no temporaries.
    x = uv[:, 0] - (width - 1) / 2
    x /= width
    y = uv[:, 1] - (height - 1) / 2
    y /= width
    r_img = x * x
    r_img += y * y
    np.sqrt(r_img, out=r_img)
    poly = np.asarray(undist_poly, dtype=np.float64)
    angle = np.full_like(r_img, poly[0])
    for coefficient in poly[1:]:  # Horner's rule, the same operations as np.polyval
        angle *= r_img
        angle += coefficient
    stretch = np.tan(angle)
    stretch /= np.maximum(r_img, _EPS, out=r_img)
    x *= stretch
    y *= stretch
    h = np.linalg.inv(camera[:, [0, 1, 3]])
    w = h[2, 0] * x
    w += h[2, 1] * y
    w += h[2, 2]
    valid = (camera_handedness(camera) * w > 0) & (angle < np.pi / 2)
    ground = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in (0, 1):
            g = h[axis, 0] * x
            g += h[axis, 1] * y
            g += h[axis, 2]
            g /= w
            valid &= np.isfinite(g)
            ground.append(g)
    invalid = ~valid
    for g in ground:
        np.copyto(g, np.nan, where=invalid)
    xy = np.stack(ground, axis=1)
    return xy, valid
