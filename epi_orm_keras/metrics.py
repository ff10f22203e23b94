"""The HCI benchmark's metrics (paper Eq. 5-6): BadPix(t) = 100 x share of
pixels with |d - gt| > t, MSE*100 = 100 mean((d - gt)^2), over the map less a
15-pixel border, within an optional mask, where both are finite.
"""

from __future__ import annotations

import math

import numpy as np

from .hci import EVAL_BORDER

BADPIX_THRESHOLDS = (0.07, 0.03, 0.01)

HCI_KEYS = tuple(f"badpix_{t}" for t in BADPIX_THRESHOLDS) + ("mse_x100",)
"""The benchmark's figures, in the order tables show them."""

METRIC_KEYS = ("mae",) + HCI_KEYS
"""The validation figures of the epoch logs (the HCI ones and the MAE)."""


def evaluation_mask(shape, border: int = EVAL_BORDER, mask=None) -> np.ndarray:
    """Bool (H, W): True inside the border (and inside ``mask`` if given)."""
    keep = np.zeros(shape, dtype=bool)
    if border * 2 >= min(shape):
        raise ValueError(f"border {border} leaves nothing of a {shape[0]}x{shape[1]} map")
    keep[border:shape[0] - border, border:shape[1] - border] = True
    if mask is not None:
        if mask.shape != tuple(shape):
            raise ValueError(f"mask shape {mask.shape} differs from map shape {tuple(shape)}")
        keep &= mask.astype(bool)
    return keep


def _errors(disp, gt, border, mask):
    disp = np.asarray(disp, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if disp.shape != gt.shape:
        raise ValueError(f"estimate shape {disp.shape} differs from GT shape {gt.shape}")
    keep = evaluation_mask(gt.shape, border, mask) & np.isfinite(disp) & np.isfinite(gt)
    return (disp - gt)[keep]


def compute_metrics(disp, gt, border: int = EVAL_BORDER, mask=None) -> dict:
    """All HCI figures: ``{"badpix_0.07", "badpix_0.03", "badpix_0.01", "mse_x100",
    "mae", "pixels"}``."""
    return summarise_errors(_errors(disp, gt, border, mask))


def summarise_errors(err: np.ndarray) -> dict:
    """:func:`compute_metrics` on a 1-D array of finite errors ``d - gt``
    (e.g. of sampled validation pixels)."""
    err = np.asarray(err, dtype=np.float64).reshape(-1)
    result = {f"badpix_{t}": float(100.0 * np.mean(np.abs(err) > t)) if err.size else float("nan")
              for t in BADPIX_THRESHOLDS}
    result["mse_x100"] = float(100.0 * np.mean(err ** 2)) if err.size else float("nan")
    result["mae"] = float(np.mean(np.abs(err))) if err.size else float("nan")
    result["pixels"] = int(err.size)
    return result


def finite(value) -> bool:
    """True for a number that is not None, NaN or infinite (an epoch loss, a score)."""
    return value is not None and math.isfinite(float(value))


SPARSIFICATION_FRACTIONS = (0.25, 0.5, 0.75, 0.9, 1.0)
"""The shares of most confident pixels that tables report."""

SPARSIFICATION_KEYS = ("badpix_0.07", "mse_x100")
"""The figures a sparsification curve follows."""


def sparsification(disp, gt, confidence, border: int = EVAL_BORDER, mask=None,
                   steps: int = 100) -> dict:
    """A confidence map's sparsification curve: each figure on the most
    confident shares of the pixels, against the oracle's ranking by true
    error; AUSE is the mean gap over ``steps`` shares (0: ranks as the error).

    Returns:
        ``{"fractions", key: [per fraction], "oracle_" + key: [...],
        "ause_" + key: float}`` for each of :data:`SPARSIFICATION_KEYS`.
    """
    disp, gt, confidence = (np.asarray(a, dtype=np.float64) for a in (disp, gt, confidence))
    if not disp.shape == gt.shape == confidence.shape:
        raise ValueError(f"shapes differ: estimate {disp.shape}, GT {gt.shape}, "
                         f"confidence {confidence.shape}")
    keep = (evaluation_mask(gt.shape, border, mask) & np.isfinite(disp) & np.isfinite(gt)
            & np.isfinite(confidence))
    err = np.abs(disp - gt)[keep]
    if not err.size:
        raise ValueError("no pixel to rank: every evaluated pixel is masked or not finite")
    by_confidence = err[np.argsort(-confidence[keep], kind="stable")]
    by_error = np.sort(err)
    counts = np.arange(1, err.size + 1)

    def curves(ranked):
        return {"badpix_0.07": 100.0 * np.cumsum(ranked > 0.07) / counts,
                "mse_x100": 100.0 * np.cumsum(ranked ** 2) / counts}

    def at(curve, fraction):
        return float(curve[max(1, math.ceil(fraction * err.size)) - 1])

    ranked, oracle = curves(by_confidence), curves(by_error)
    grid = np.arange(1, steps + 1) / steps
    result = {"fractions": list(SPARSIFICATION_FRACTIONS)}
    for key in SPARSIFICATION_KEYS:
        result[key] = [at(ranked[key], f) for f in SPARSIFICATION_FRACTIONS]
        result[f"oracle_{key}"] = [at(oracle[key], f) for f in SPARSIFICATION_FRACTIONS]
        result[f"ause_{key}"] = float(np.mean([at(ranked[key], f) - at(oracle[key], f)
                                               for f in grid]))
    return result
