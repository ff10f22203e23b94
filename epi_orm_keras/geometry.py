"""A disparity map in scene units: depth, surface normals and a coloured
point cloud from the rig in ``parameters.cfg``, by the HCI evaluation
toolkit's formulas (its ``disp2depth``, ``get_depth_normals`` and
``point_cloud.convert``), so that exported depth matches the benchmark's
``gt_depth_lowres.pfm``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .formats import LightFieldError, SceneParameters, atomic_path

_RIG = ("baseline_mm", "focal_length_mm", "sensor_size_mm", "focus_distance_m")


def _rig(params: SceneParameters, shape) -> tuple:
    missing = [name for name in _RIG if getattr(params, name) is None]
    if missing:
        raise LightFieldError(f"parameters.cfg lacks {', '.join(missing)}: depth needs the rig")
    width = params.image_resolution_x_px or shape[1]
    height = params.image_resolution_y_px or shape[0]
    return (params.baseline_mm, params.focal_length_mm, params.sensor_size_mm,
            params.focus_distance_m, max(width, height))


def disparity_to_depth(disparity: np.ndarray, params: SceneParameters) -> np.ndarray:
    """(H, W) depth in metres of a disparity map (px, HCI sign), in its float dtype:
    ``1 / (1000 s d / (b f max(W, H)) + 1 / focus)``.

    Raises:
        LightFieldError: the parameters lack the rig.
    """
    baseline, focal, sensor, focus, size = _rig(params, np.shape(disparity))
    q = baseline * focal * size
    disparity = np.asarray(disparity)
    if not np.issubdtype(disparity.dtype, np.floating):
        disparity = disparity.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):      # in the map's dtype, as the toolkit
        return 1.0 / ((1000.0 * sensor) * disparity / q + 1.0 / focus)


def convolve3x3(image: np.ndarray, kernel: np.ndarray, pad: str) -> np.ndarray:
    """A true convolution of ``image`` with a 3x3 ``kernel``, same size, its
    border from ``np.pad`` mode ``pad``: ``"wrap"`` is
    ``scipy.signal.convolve2d(..., boundary="wrap")``, ``"symmetric"`` is
    ``scipy.ndimage.convolve``'s default ``reflect``."""
    flipped = kernel[::-1, ::-1]
    padded = np.pad(image, 1, mode=pad)
    height, width = image.shape
    out = np.zeros((height, width), np.float64)
    for dy in range(3):
        for dx in range(3):
            if flipped[dy, dx]:
                out += flipped[dy, dx] * padded[dy:dy + height, dx:dx + width]
    return out


def depth_normals(depth: np.ndarray, params: SceneParameters) -> np.ndarray:
    """float64 (H, W, 3) unit surface normals of a depth map, the toolkit's
    way: camera-space x and y from the sensor, derivatives by a 3x3 Scharr
    kernel / 64 with wrapped borders."""
    _, focal, sensor, _, _ = _rig(params, np.shape(depth))
    zz = np.asarray(depth, np.float64)
    h, w = zz.shape
    xx, yy = np.meshgrid(np.arange(h), np.arange(w))        # the toolkit's order (square maps)
    xx = (xx / (h - 1.0) * 0.5) * sensor * zz / focal
    yy = (yy / (w - 1.0) * 0.5) * sensor * zz / focal
    kernel = np.asarray([[3., 10., 3.], [0., 0., 0.], [-3., -10., -3.]]) / 64.0
    dxdx, dydx, dzdx = (convolve3x3(a, kernel, "wrap") for a in (xx, yy, zz))
    dxdy, dydy, dzdy = (convolve3x3(a, kernel.T, "wrap") for a in (xx, yy, zz))
    normals = np.stack([dzdx * dxdy - dxdx * dzdy,
                        -(dydx * dzdy - dzdx * dydy),
                        -(dxdx * dydy - dydx * dxdy)], axis=2)
    with np.errstate(divide="ignore", invalid="ignore"):
        return normals / np.linalg.norm(normals, axis=2, keepdims=True)


def point_cloud(disparity: np.ndarray, params: SceneParameters, colours=None) -> np.ndarray:
    """float64 (N, 6) points ``x y z r g b`` (mm, the camera looking down -z)
    of every finite pixel, the toolkit's ``point_cloud.convert``; ``colours``:
    the centre view (H, W, 3), else black."""
    disparity = np.asarray(disparity, np.float64)
    height, width = disparity.shape
    baseline, focal, sensor, focus, size = _rig(params, disparity.shape)
    focus_mm = focus * 1000.0
    b = baseline * focal * size
    xx, yy = np.meshgrid(np.arange(height), np.arange(width))
    with np.errstate(divide="ignore", invalid="ignore"):
        zz = (b * focus_mm) / (disparity * focus_mm * sensor + b)
    xx = (xx / (height - 1.0) - 0.5) * sensor * zz / focal
    yy = (yy / (width - 1.0) - 0.5) * sensor * zz / focal
    points = np.zeros((disparity.size, 6))
    points[:, 0], points[:, 1], points[:, 2] = xx.ravel(), -yy.ravel(), -zz.ravel()
    if colours is not None:
        points[:, 3:] = np.asarray(colours)[..., :3].reshape(-1, 3)
    return points[np.isfinite(points).all(axis=1)]


def write_ply(path, points: np.ndarray) -> Path:
    """Write ``points`` (N, 6) as a binary little-endian PLY of float x, y, z
    and uchar red, green, blue (MeshLab, Open3D, CloudCompare read it), atomically."""
    points = np.asarray(points)
    record = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                       ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rows = np.empty(len(points), record)
    for i, name in enumerate(("x", "y", "z")):
        rows[name] = points[:, i]
    for i, name in enumerate(("red", "green", "blue")):
        rows[name] = np.clip(np.rint(points[:, 3 + i]), 0, 255)
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(points)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              "end_header\n").encode("ascii")
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            handle.write(header)
            handle.write(rows.tobytes())
    return path


def read_ply(path) -> np.ndarray:
    """(N, 6) float64 points of a PLY :func:`write_ply` wrote (for checks)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    record = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                       ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rows = np.frombuffer(data[end:], record)
    return np.stack([rows[name].astype(np.float64) for name in record.names], axis=1)
