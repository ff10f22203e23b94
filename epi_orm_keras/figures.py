"""The evaluation's figures: a scene's panels, the comparison of several
maps, the evaluation toolkit's overview and BadPix curve (PNG, matplotlib
without pyplot state)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import hci, metrics, toolkit
from .formats import write_atomic
from .lightfield import LightField


def badpix_map(disp: np.ndarray, gt: np.ndarray, centre: np.ndarray,
               threshold: float = 0.07, border: int = hci.EVAL_BORDER) -> np.ndarray:
    """uint8 (H, W, 3) error map: the dimmed centre view, bad pixels red
    (|d - gt| > threshold), the excluded border dark grey."""
    grey = centre.astype(np.float32).mean(axis=2, keepdims=True) * 0.6
    image = np.repeat(grey, 3, axis=2)
    bad = ~(np.abs(disp - gt) <= threshold)     # NaN counts as bad
    image[bad] = (230, 30, 30)
    keep = metrics.evaluation_mask(gt.shape, border)
    image[~keep] = 40
    return image.round().astype(np.uint8)


def scene_figure(lf: LightField, disp: np.ndarray, scores: dict | None = None,
                 confidence: np.ndarray | None = None, title: str = "", scored: bool = True):
    """A scene's figure, each panel at about the map's own size: the centre
    view, the disparity (colour bar in px), with GT the GT and the BadPix 0.07
    error map (legend; BadPix in % and MSE in its title), and
    the confidence map (colour bar) when there is one.

    Returns:
        A matplotlib ``Figure`` (no pyplot state): one axes per panel, each
        colour bar an axes of its own labelled with its quantity.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    with_gt = lf.gt_disp is not None and scored
    panels = 2 + 2 * with_gt + (confidence is not None)
    height, width = disp.shape
    inches = max(width, height) / 100.0          # a map's pixels at about their own size
    fig = Figure(figsize=((inches + 1.2) * panels, inches + 0.9), dpi=100)
    FigureCanvasAgg(fig)
    axes = list(fig.subplots(1, panels, squeeze=True))
    fig.suptitle(f"{lf.name}" + (f" ({title})" if title else ""))
    axes[0].imshow(lf.centre)
    axes[0].set_title("centre view")
    lo, hi = display_range(lf, disp)
    image = axes[1].imshow(disp, cmap="viridis", vmin=lo, vmax=hi)
    fig.colorbar(image, ax=axes[1], fraction=0.046, pad=0.04).set_label("disparity (px)")
    axes[1].set_title("disparity" + (" (range of the GT)" if lf.gt_disp is not None else ""))
    panel = 2
    if with_gt:
        image = axes[panel].imshow(lf.gt_disp, cmap="viridis", vmin=lo, vmax=hi)
        fig.colorbar(image, ax=axes[panel], fraction=0.046, pad=0.04).set_label("disparity (px)")
        axes[panel].set_title("ground truth")
        panel += 1
        axes[panel].imshow(badpix_map(disp, lf.gt_disp, lf.centre))
        text = (f"BadPix 0.07 {scores['badpix_0.07']:.2f} %, MSE*100 {scores['mse_x100']:.3f}"
                if scores else "error")
        axes[panel].set_title(text)
        axes[panel].legend(handles=[Patch(color=(0.9, 0.12, 0.12), label="|error| > 0.07 px"),
                                    Patch(color=(0.16, 0.16, 0.16), label="not scored (border)")],
                           loc="lower right", fontsize=8, framealpha=0.85)
        panel += 1
    if confidence is not None:
        image = axes[panel].imshow(confidence, cmap="magma", vmin=0, vmax=1)
        fig.colorbar(image, ax=axes[panel], fraction=0.046, pad=0.04).set_label(
            "confidence (1: the 8 copies agree)")
        axes[panel].set_title("confidence (--tta)")
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    return fig


def figure_png(fig) -> bytes:
    """A matplotlib Figure as PNG bytes."""
    import io as stdio

    buffer = stdio.BytesIO()
    fig.savefig(buffer, format="png")
    return buffer.getvalue()


def display_range(lf: LightField, disp: np.ndarray) -> tuple[float, float]:
    """Colour range of a disparity figure: the GT's range, else the map's 1-99th percentile."""
    if lf.gt_disp is not None:
        return float(np.nanmin(lf.gt_disp)), float(np.nanmax(lf.gt_disp))
    finite = disp[np.isfinite(disp)]
    if not finite.size:
        return -1.0, 1.0
    lo, hi = np.percentile(finite, [1, 99])
    return float(lo), float(hi)


def comparison_figure(lf: LightField, entries: list, path) -> None:
    """A PNG comparing ``entries`` ``[(label, disparity, metrics or None)]`` on
    one scene: the centre view and GT, then per weights its map (the GT's
    colour range) and BadPix 0.07 error map."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    lo, hi = display_range(lf, entries[0][1])
    rows = 1 + len(entries)
    fig = Figure(figsize=(7.0, 3.3 * rows), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, 2, squeeze=False)
    axes[0, 0].imshow(lf.centre)
    axes[0, 0].set_title(f"{lf.name}: centre view")
    if lf.gt_disp is not None:
        image = axes[0, 1].imshow(lf.gt_disp, cmap="viridis", vmin=lo, vmax=hi)
        fig.colorbar(image, ax=axes[0, 1], fraction=0.046, pad=0.04)
        axes[0, 1].set_title("ground truth")
    for row, (label, disp, scores) in enumerate(entries, start=1):
        image = axes[row, 0].imshow(disp, cmap="viridis", vmin=lo, vmax=hi)
        fig.colorbar(image, ax=axes[row, 0], fraction=0.046, pad=0.04)
        axes[row, 0].set_title(label)
        if lf.gt_disp is not None:
            axes[row, 1].imshow(badpix_map(disp, lf.gt_disp, lf.centre))
            text = f"BadPix 0.07 {scores['badpix_0.07']:.2f} %" if scores else "BadPix 0.07"
            axes[row, 1].set_title(f"{label}: {text}")
    for ax in axes.ravel():
        ax.set_axis_off()
    fig.tight_layout()
    write_atomic(Path(path), figure_png(fig))


def toolkit_overview(lf: LightField, entries: list, path) -> None:
    """The toolkit's per-scene overview as a PNG: the centre view and each
    method's map (px), then per applicable metric its region mask and each
    method's visualisation over it, the score in the title, a colour bar with
    units. ``entries``: ``[(label, disparity, [toolkit.Score])]``, scores in one order."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    metrics_rows = entries[0][2]
    rows, cols = 1 + len(metrics_rows), 1 + len(entries)
    fig = Figure(figsize=(2.6 * cols + 0.6, 2.4 * rows), dpi=90)
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False)
    lo, hi = display_range(lf, entries[0][1])
    axes[0, 0].imshow(lf.centre)
    axes[0, 0].set_title(f"{lf.name}: centre view", fontsize=8)
    for col, (label, disp, _) in enumerate(entries, start=1):
        image = axes[0, col].imshow(disp, cmap="viridis", vmin=lo, vmax=hi, interpolation="none")
        axes[0, col].set_title(label, fontsize=8)
        fig.colorbar(image, ax=axes[0, col], fraction=0.046, pad=0.03).set_label("px", fontsize=7)
    grey = lf.centre.astype(np.float32).mean(axis=2) / 255.0
    for row, first in enumerate(metrics_rows, start=1):
        region = np.isfinite(first.vis)
        axes[row, 0].imshow(grey, cmap="gray", vmin=0, vmax=1)
        axes[row, 0].imshow(np.ma.masked_array(region, ~region), cmap="cool", alpha=0.6,
                            vmin=0, vmax=1)
        axes[row, 0].set_title(f"{first.name}: region", fontsize=8)
        for col, (label, disp, scores) in enumerate(entries, start=1):
            score = scores[row - 1]
            axes[row, col].imshow(disp, cmap="gray", vmin=lo, vmax=hi, interpolation="none")
            image = axes[row, col].imshow(np.ma.masked_invalid(score.vis), cmap=score.cmap,
                                          vmin=score.vmin, vmax=score.vmax, interpolation="none")
            value = f"{score.value:.2f}" + ("%" if score.unit == "%" else "")
            axes[row, col].set_title(f"{score.name}: {value}", fontsize=7)
            bar = fig.colorbar(image, ax=axes[row, col], fraction=0.046, pad=0.03)
            bar.set_label("bad (1) / good (0)" if score.unit == "%" else score.unit, fontsize=6)
            bar.ax.tick_params(labelsize=6)
    for ax in axes.ravel():
        ax.set_axis_off()
    fig.tight_layout()
    write_atomic(Path(path), figure_png(fig))


def badpix_curve(lf: LightField, entries: list, path) -> None:
    """The toolkit's BadPix series as a PNG: the share of pixels within each
    threshold (0-0.1 px) of the GT, a line per method. ``entries``: ``[(label, disparity)]``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for label, disp in entries:
        ax.plot(toolkit.BAD_PIX_SERIES, toolkit.bad_pix_series(disp, lf.gt_disp), "-D",
                markersize=2.5, lw=1.3, label=label)
    for t in (0.01, 0.03, 0.07):
        ax.axvline(t, color="k", lw=0.8, ls=":")
    ax.axhline(25, color="k", lw=0.8, ls=":")            # Q25: 25 % of the pixels within it
    ax.set_xlabel("threshold on the absolute disparity error (px)")
    ax.set_ylabel("pixels within the threshold (%)")
    ax.set_ylim(0, 103)
    ax.set_xlim(0, float(toolkit.BAD_PIX_SERIES[-1]))
    ax.set_title(f"{lf.name}: BadPix(t) (the evaluation toolkit's bad_pix_series)")
    ax.legend(frameon=False, loc="lower right")
    fig.tight_layout()
    write_atomic(Path(path), figure_png(fig))
