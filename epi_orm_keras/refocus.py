"""EPI refocusing (EPIR, paper Sec. 3.4, Eq. 3-4):
``L'[r, c](y, x) = L[r, c](y - alpha (r-4), x - alpha (c-4))`` turns every
disparity d into d - alpha (README "Conventions"); bilinear with clamped
edges, as the original's MATLAB augmentation.
"""

from __future__ import annotations

import numpy as np

from .hci import CENTRE_VIEW
from .lightfield import LightField


def sample_bilinear(image: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """(H, W[, C]) ``image`` sampled bilinearly, edges clamped, at float
    coordinates of shape S: float32 S (+ (C,))."""
    height, width = image.shape[:2]
    ys = np.clip(np.asarray(ys, dtype=np.float32), 0, height - 1)
    xs = np.clip(np.asarray(xs, dtype=np.float32), 0, width - 1)
    y0 = np.floor(ys).astype(np.intp)
    x0 = np.floor(xs).astype(np.intp)
    y1 = np.minimum(y0 + 1, height - 1)
    x1 = np.minimum(x0 + 1, width - 1)
    ty = ys - y0
    tx = xs - x0
    if image.ndim == 3:
        ty, tx = ty[..., None], tx[..., None]
    img = image.astype(np.float32, copy=False)
    top = img[y0, x0] * (1 - tx) + img[y0, x1] * tx
    bottom = img[y1, x0] * (1 - tx) + img[y1, x1] * tx
    return top * (1 - ty) + bottom * ty


def shift_view(image: np.ndarray, dy: float, dx: float) -> np.ndarray:
    """float32 ``out(y, x) = image(y + dy, x + dx)``: :func:`sample_bilinear`'s
    numbers for a constant shift, separably and cheaper."""
    img = image.astype(np.float32, copy=False)
    for axis, shift in ((0, dy), (1, dx)):
        size = img.shape[axis]
        coords = np.clip(np.arange(size, dtype=np.float64) + shift, 0, size - 1)
        lo = np.floor(coords).astype(np.intp)
        hi = np.minimum(lo + 1, size - 1)
        frac = (coords - lo).astype(np.float32)
        shape = [1] * img.ndim
        shape[axis] = size
        frac = frac.reshape(shape)
        img = np.take(img, lo, axis=axis) * (1 - frac) + np.take(img, hi, axis=axis) * frac
    return img


def refocus_views(views: dict, alpha: float, centre: int = CENTRE_VIEW) -> dict:
    """``{(row, col): float32 (H, W, C)}``, the views refocused by ``alpha``
    px per view step (Eq. 4), not rounded."""
    return {(r, c): shift_view(img, -alpha * (r - centre), -alpha * (c - centre))
            for (r, c), img in views.items()}


def refocus_light_field(lf: LightField, alpha: float) -> LightField:
    """A refocused copy of a light field; its GT becomes ``gt - alpha``."""
    gt = None if lf.gt_disp is None else (lf.gt_disp - np.float32(alpha)).astype(np.float32)
    return LightField(name=f"{lf.name}@{alpha:+.4f}", views=refocus_views(lf.views, alpha,
                                                                         lf.grid // 2),
                      gt_disp=gt, params=lf.params, masks=lf.masks, path=lf.path, grid=lf.grid)


def refocus_schedule(disp_min: float, disp_max: float, n_levels: int) -> np.ndarray:
    """float64 (max(n_levels, 1),): ``n_levels`` alphas evenly across the
    disparity range (the paper's 8); 0 or 1 level: alpha 0 alone (EPIR off)."""
    if n_levels < 0:
        raise ValueError(f"n_levels must be >= 0, got {n_levels}")
    if disp_max < disp_min:
        raise ValueError(f"disparity range is reversed: disp_min={disp_min}, disp_max={disp_max}")
    if n_levels <= 1:
        return np.zeros(1)
    return np.linspace(disp_min, disp_max, n_levels)


def warp_to_centre(view: np.ndarray, disparity: np.ndarray, row: int, col: int,
                   centre: int = CENTRE_VIEW) -> np.ndarray:
    """float32 ``view(y - d (row-4), x - d (col-4))`` for a centre-view
    disparity map d: the centre view wherever the point is visible in both."""
    height, width = disparity.shape
    yy, xx = np.meshgrid(np.arange(height, dtype=np.float32), np.arange(width, dtype=np.float32),
                         indexing="ij")
    return sample_bilinear(view, yy - disparity * (row - centre), xx - disparity * (col - centre))
