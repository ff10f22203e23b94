"""The HCI evaluation toolkit's metrics (Honauer et al., ACCV 2016; its
``metrics/general_metrics.py``, ``region_metrics.py``, ``stratified_metrics.py``
and ``scenes/``), computed as its code computes them, under its ids.

Conventions it fixes and this module keeps:

- the evaluation region is the map less 15 px on each side (at the GT's scale);
- BadPix counts a non-finite estimate as *not* bad (its mask keeps every
  pixel where ``|d - gt| > t`` is defined, and a NaN comparison is False);
  MSE and Q25 drop non-finite pixels;
- Bumpiness is 100 x the mean of ``min(||H(d - gt)||_F, 0.05)``, H from
  scikit-image 0.11's Scharr filters (its pinned version): kernel
  ``[[3, 10, 3], [0, 0, 0], [-3, -10, -3]] / 16`` applied by
  ``scipy.ndimage.convolve`` (mode ``reflect``: the edge pixel repeated),
  then the outermost row and column set to 0 (``_mask_filter_result``);
  ``scharr_v`` is the transposed kernel;
- MAE is the median angle (degrees) between the normals of both depth maps
  (:func:`geometry.depth_normals`).

The toolkit scores Discontinuities, Fine Fattening / Thinning and the
stratified metrics (and, on backgammon, dots and stripes, the general ones)
on the 10x high-resolution GT. With the low-resolution GT only, those are
computed on it and carry ``_lowres`` in their id and "(low res)" in their
name: not the benchmark's figure.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

import numpy as np

from . import geometry, hci
from .formats import SceneParameters

BAD_PIX_THRESH = 0.07
BOUNDARY = hci.EVAL_BORDER
LOWRES = "lowres"
BAD_PIX_SERIES = np.arange(0, 0.102, 0.002)
"""The toolkit's BadPix(t) curve thresholds (``bad_pix_series.THRESHOLDS``)."""

_SCHARR_H = np.array([[3., 10., 3.], [0., 0., 0.], [-3., -10., -3.]]) / 16.0


def _valid(values: np.ndarray) -> np.ndarray:
    return np.isfinite(values)


def boundary_mask(shape, offset: int = BOUNDARY) -> np.ndarray:
    """bool (H, W): True but for ``offset`` px on each side."""
    mask = np.zeros(shape, bool)
    mask[offset:shape[0] - offset, offset:shape[1] - offset] = True
    return mask


def _percentage(total, part) -> float:
    return float("nan") if total == 0 else 100.0 * part / float(total)


def scharr_h(image: np.ndarray) -> np.ndarray:
    """scikit-image 0.11's ``filters.scharr_h`` (module docstring)."""
    out = geometry.convolve3x3(np.asarray(image, np.float64), _SCHARR_H, "symmetric")
    out[0, :] = out[-1, :] = 0
    out[:, 0] = out[:, -1] = 0
    return out


def scharr_v(image: np.ndarray) -> np.ndarray:
    """scikit-image 0.11's ``filters.scharr_v``."""
    out = geometry.convolve3x3(np.asarray(image, np.float64), _SCHARR_H.T, "symmetric")
    out[0, :] = out[-1, :] = 0
    out[:, 0] = out[:, -1] = 0
    return out


def bumpiness(disp: np.ndarray, gt: np.ndarray, clip: float = 0.05) -> np.ndarray:
    """float64 (H, W): the clipped Frobenius norm of the Hessian of ``disp - gt``."""
    diff = np.asarray(disp, np.float64) - np.asarray(gt, np.float64)
    dx, dy = scharr_v(diff), scharr_h(diff)
    total = np.sqrt(scharr_v(dx) ** 2 + scharr_h(dx) ** 2 + scharr_h(dy) ** 2
                    + scharr_v(dy) ** 2)
    return np.clip(total, 0, clip)


def angular_error(disp, gt, params: SceneParameters) -> np.ndarray:
    """float64 (H, W) degrees between the surface normals of both maps' depths."""
    a = geometry.depth_normals(geometry.disparity_to_depth(disp, params), params)
    b = geometry.depth_normals(geometry.disparity_to_depth(gt, params), params)
    with np.errstate(invalid="ignore"):
        return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=2), -1.0, 1.0)))


# ---------------------------------------------------------------- the scores

@dataclasses.dataclass(frozen=True)
class Score:
    """One metric on one map: its toolkit ``id`` (``_lowres`` appended where
    the toolkit uses the high-res GT), ``name``, ``value`` and a float
    visualisation ``vis`` (H, W; NaN outside the evaluated region) with its
    colour range and map for figures."""

    id: str
    name: str
    value: float
    vis: np.ndarray
    vmin: float
    vmax: float
    cmap: str
    unit: str


def _badpix(disp, gt, region, thresh):
    with np.errstate(invalid="ignore"):
        bad = np.abs(disp - gt) > thresh
    value = _percentage(region.sum(), bad[region].sum())
    return value, np.where(region, bad.astype(np.float64), np.nan)


def _mse(disp, gt, region):
    keep = region & _valid(disp) & _valid(gt)
    with np.errstate(invalid="ignore"):
        sq = np.square(gt - disp)
    return float(np.average(sq[keep]) * 100) if keep.any() else float("nan"), \
        np.where(keep, gt - disp, np.nan)


def _quantile(disp, gt, region, percentage=25):
    with np.errstate(invalid="ignore"):
        diffs = np.abs(disp - gt) * 100
    keep = region & _valid(diffs) & _valid(disp)
    ordered = np.sort(diffs[keep])
    if not ordered.size:
        return float("nan"), np.full(disp.shape, np.nan)
    return float(ordered[int(ordered.size * percentage / 100.0)]), np.where(keep, diffs, np.nan)



def _bump(disp, gt, region):
    values = bumpiness(disp, gt)
    keep = region & _valid(values)
    return 100 * float(np.sum(values[keep])) / float(np.sum(keep)) if keep.any() else \
        float("nan"), np.where(keep, values * 100, np.nan)


def _mae(disp, gt, region, params):
    errors = angular_error(disp, gt, params)
    keep = region & _valid(disp) & _valid(errors)
    return float(np.median(errors[keep])) if keep.any() else float("nan"), \
        np.where(keep, errors, np.nan)


def _signed(disp, gt, region, thresh, fattening: bool):
    with np.errstate(invalid="ignore"):
        hit = (gt - disp) < thresh if fattening else (gt - disp) > thresh
    return _percentage(region.sum(), (hit & region).sum()), np.where(region, hit * 1.0, np.nan)


def _backgammon(disp, gt, region, fattening: bool):
    width = gt.shape[1]
    column = gt[:, 14:15] if fattening else gt[:, width - 11:width - 10]
    half = 0.5 * (np.broadcast_to(column, gt.shape) + gt)
    with np.errstate(invalid="ignore"):
        hit = disp > half if fattening else disp < half
    return _percentage(region.sum(), (hit & region).sum()), np.where(region, hit * 1.0, np.nan)


def _missed_dots(disp, gt, boxes, dots, region, thresh=0.4, bad_share=50):
    diffs = np.abs(gt - disp)
    vis = np.zeros(disp.shape, np.float64)
    box_ids = [b for b in sorted(np.unique(boxes)) if b != 0]
    labels = [d for d in np.unique(dots) if 0 < d < 9]        # the nine biggest dots per box
    total, found = len(labels) * len(box_ids), 0
    for box in box_ids:
        in_box = boxes == box
        for index in range(len(labels)):
            dot = (dots == index + 1) & in_box
            values = diffs[dot]
            with np.errstate(invalid="ignore"):
                share = _percentage(values.size, np.sum(values > thresh)) if values.size \
                    else float("nan")
            if share < bad_share:
                found += 1
            else:
                vis[dot] = 1
    return _percentage(total, total - found), np.where(region, vis, np.nan)


@dataclasses.dataclass(frozen=True)
class _Metric:
    id: str
    name: str
    masks: tuple            # mask files (without _lowres.png) the metric needs
    high_res: bool
    score: Callable
    vmin: float = 0.0
    vmax: float = 1.0
    cmap: str = "RdYlGn_r"
    unit: str = "%"


def _general(high_res: bool) -> list:
    return [
        _Metric("mse_100", "MSE", (), high_res, lambda d, g, r, m, p: _mse(d, g, r),
                -0.2, 0.2, "seismic", "px² x 100"),
        *[_Metric(f"badpix_{t:0.3f}".replace(".", ""), f"BadPix({t:0.2f})", (), high_res,
                  (lambda t: lambda d, g, r, m, p: _badpix(d, g, r, t))(t))
          for t in (0.01, 0.03, 0.07)],
        _Metric("q_25_100", "Q25", (), high_res, lambda d, g, r, m, p: _quantile(d, g, r),
                0, 50, "YlOrRd", "px x 100"),
    ]


_REGION = [
    _Metric("bumpiness_planes_100_0050", "Bumpiness Planes", ("mask_planes",), False,
            lambda d, g, r, m, p: _bump(d, g, r), 0, 5, "viridis", "x 100"),
    _Metric("bumpiness_contin_surfaces_100_0050", "Bumpiness Contin. Surfaces",
            ("mask_smooth_surfaces",), False, lambda d, g, r, m, p: _bump(d, g, r), 0, 5,
            "viridis", "x 100"),
    _Metric("mae_planes", "MAE Planes", ("mask_planes",), False,
            lambda d, g, r, m, p: _mae(d, g, r, p), 0, 80, "RdYlGn_r", "°"),
    _Metric("mae_contin_surfaces", "MAE Contin. Surfaces", ("mask_smooth_surfaces",), False,
            lambda d, g, r, m, p: _mae(d, g, r, p), 0, 80, "RdYlGn_r", "°"),
    _Metric("discontinuities_0070", "Discontinuities", ("mask_discontinuities",), True,
            lambda d, g, r, m, p: _badpix(d, g, r, BAD_PIX_THRESH)),
    _Metric("fine_fattening_0150", "Fine Fattening", ("mask_fine_surrounding",), True,
            lambda d, g, r, m, p: _signed(d, g, r, -0.15, True)),
    _Metric("fine_thinning_0150", "Fine Thinning", ("mask_fine",), True,
            lambda d, g, r, m, p: _signed(d, g, r, 0.15, False)),
]

_STRATIFIED = {
    "backgammon": (True, [
        _Metric("backgammon_fattening_0070", "Backgammon: Fattening",
                ("mask_foreground_fattening",), True,
                lambda d, g, r, m, p: _backgammon(d, g, r, True)),
        _Metric("backgammon_thinning_0070", "Backgammon: Thinning",
                ("mask_foreground_thinning",), True,
                lambda d, g, r, m, p: _backgammon(d, g, r, False))]),
    "pyramids": (False, [
        _Metric("bumpiness_slanted_100_0050", "Pyramids: Bump. Slanted",
                ("mask_sphere_in", "mask_sphere_out", "mask_pyramids"), False,
                lambda d, g, r, m, p: _bump(d, g, r), 0, 5, "viridis", "x 100"),
        _Metric("bumpiness_parallel_100_0050", "Pyramids: Bump. Parallel", ("mask_plane",),
                False, lambda d, g, r, m, p: _bump(d, g, r), 0, 5, "viridis", "x 100")]),
    "dots": (True, [
        _Metric("background_mse_100", "Dots: Background MSE", ("mask_background",), True,
                lambda d, g, r, m, p: _mse(d, g, r), -0.2, 0.2, "seismic", "px² x 100"),
        _Metric("missed_dots_50_0400", "Dots: Missed Dots", ("mask_boxes", "mask_dots_by_size"),
                True, lambda d, g, r, m, p: _missed_dots(d, g, m["mask_boxes"],
                                                         m["mask_dots_by_size"], r))]),
    "stripes": (True, [
        _Metric("low_texture_0070", "Stripes: Low Texture", ("mask_low_texture",), True,
                lambda d, g, r, m, p: _badpix(d, g, r, BAD_PIX_THRESH)),
        _Metric("dark_stripes_0070", "Stripes: Dark Stripes", ("mask_high_contrast",), True,
                lambda d, g, r, m, p: _badpix(d, g, r, BAD_PIX_THRESH)),
        _Metric("bright_stripes_0070", "Stripes: Bright Stripes", ("mask_low_contrast",), True,
                lambda d, g, r, m, p: _badpix(d, g, r, BAD_PIX_THRESH))]),
}

_LABEL_MASKS = {"mask_boxes", "mask_dots_by_size"}
"""Masks of integer labels, not of a region."""


def read_masks(folder) -> dict:
    """``{mask name: array}`` of a scene folder's ``mask_*_lowres.png``: bool
    regions, integer labels for :data:`_LABEL_MASKS` (first channel of a colour PNG)."""
    from .lightfield import read_image

    masks = {}
    for path in sorted(Path(folder).glob(f"mask_*_{LOWRES}.png")) if folder else []:
        name = path.name[:-len(f"_{LOWRES}.png")]
        image = read_image(path, "mask image")
        image = image[..., 0] if image.ndim == 3 else image
        masks[name] = image.astype(np.int64) if name in _LABEL_MASKS else image > 0
    return masks


def applicable(scene: str, masks: dict) -> list:
    """The metrics the toolkit scores on ``scene`` whose mask files are here."""
    general_high, specific = _STRATIFIED.get(scene, (False, _REGION))
    return [m for m in _general(general_high) + specific if all(n in masks for n in m.masks)]


def scene_scores(disp: np.ndarray, gt: np.ndarray, scene: str, params: SceneParameters,
                 masks: dict) -> list[Score]:
    """Every applicable toolkit metric of ``disp`` against the low-resolution ``gt``.

    Args:
        disp, gt: (H, W) disparity maps (px).
        scene: the scene's name (the stratified scenes have metrics of their own).
        params: its parameters.cfg (MAE needs the rig).
        masks: :func:`read_masks`.

    Returns:
        [Score], general metrics first, in the toolkit's order.
    """
    disp, gt = np.asarray(disp), np.asarray(gt)      # each metric computes in the toolkit's dtypes
    base = boundary_mask(gt.shape)
    scores = []
    for metric in applicable(scene, masks):
        region = base.copy()
        regions = [masks[n] for n in metric.masks if n not in _LABEL_MASKS]
        if regions:
            region &= np.logical_or.reduce(regions)
        value, vis = metric.score(disp, gt, region, masks, params)
        suffix_id, suffix = ("_lowres", " (low res)") if metric.high_res else ("", "")
        scores.append(Score(metric.id + suffix_id, metric.name + suffix, float(value), vis,
                            metric.vmin, metric.vmax, metric.cmap, metric.unit))
    return scores


def bad_pix_series(disp: np.ndarray, gt: np.ndarray, thresholds=BAD_PIX_SERIES,
                   penalize_missing: bool = False) -> np.ndarray:
    """float64 (T,): the share (%) of pixels of the evaluation region whose
    error is at most each threshold, the toolkit's ``bad_pix_series``
    (``penalize_missing``: a non-finite estimate counts as wrong)."""
    disp = np.asarray(disp, np.float64)
    diffs = np.abs(disp - np.asarray(gt, np.float64))
    valid = _valid(disp) & _valid(diffs)
    region = boundary_mask(gt.shape)
    if penalize_missing:
        diffs = np.where(valid, diffs, np.max(thresholds) + 100)[region]
    else:
        diffs = diffs[region & valid]
    if not diffs.size:
        return np.full(len(thresholds), np.nan)
    return np.array([100 - 100.0 * np.sum(diffs > t) / diffs.size for t in thresholds])
