"""Independent numpy references the tests compare the package against."""

import numpy as np

from epi_orm_keras.hci import EVAL_BORDER
from epi_orm_keras.refocus import warp_to_centre


def _errors(disp, gt, border, mask):
    disp, gt = np.asarray(disp, np.float64), np.asarray(gt, np.float64)
    keep = np.zeros(gt.shape, bool)
    keep[border:gt.shape[0] - border, border:gt.shape[1] - border] = True
    if mask is not None:
        keep &= mask
    keep &= np.isfinite(disp) & np.isfinite(gt)
    return (disp - gt)[keep]


def badpix(disp, gt, threshold=0.07, border=EVAL_BORDER, mask=None) -> float:
    """Percentage of scored pixels with |disp - gt| > threshold."""
    return float(100.0 * np.mean(np.abs(_errors(disp, gt, border, mask)) > threshold))


def mse100(disp, gt, border=EVAL_BORDER, mask=None) -> float:
    """100 x the mean squared error over the scored pixels."""
    return float(100.0 * np.mean(_errors(disp, gt, border, mask) ** 2))


def warp_error(lf, disparity, border=EVAL_BORDER, mask=None) -> float:
    """Mean absolute grey-level difference between the centre view and every
    loaded side view warped into it with ``disparity`` (low at the true one)."""
    c = lf.grid // 2
    centre = lf.centre.astype(np.float32)
    keep = np.zeros(disparity.shape, dtype=bool)
    keep[border:disparity.shape[0] - border, border:disparity.shape[1] - border] = True
    if mask is not None:
        keep &= mask
    errors = [np.abs(warp_to_centre(view, disparity, r, col, c) - centre)[keep].mean()
              for (r, col), view in lf.views.items() if (r, col) != (c, c)]
    return float(np.mean(errors))
