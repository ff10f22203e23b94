"""Full-resolution disparity maps, HCI submission files, metrics and figures.

One patch pair per pixel and no post-processing, as the original's test, cut by
:func:`epi.cut_patch_pairs` in chunks, so memory stays bounded; border pixels
use edge padding, so the map is the full H x W (the original left the 14-pixel
border out).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import keras
import numpy as np

from . import epi, hci, map_files, metrics, symmetry, toolkit
from .formats import write_atomic
from .lightfield import LightField
from .inference import DEFAULT_BATCH, confidence as confidence_of, predict_maps
from .model import config_from_model

ARRAY_FIELDS = ("disparity", "confidence", "toolkit_scores")
""":class:`SceneResult` fields that stay in memory (figures), never in metrics.json."""


@dataclasses.dataclass
class SceneResult:
    """One scene's map from one weights file or published source, as
    metrics.json records it (:meth:`to_json`) and the tables read it.

    Attributes:
        scene: the scene's name.
        weights: the row's label (weights file or published source).
        runtime_s: seconds to predict (the benchmark's runtime), NaN if unknown.
        shape: the map's [H, W]; input_y_order: the patches' view order;
            tta: the symmetries' names (None: one prediction) - predicted maps.
        metrics: the paper's figures (:func:`metrics.compute_metrics`);
            masks: the same per region mask; toolkit: ``{id: value}`` and
            toolkit_names: ``{id: name}`` (:mod:`toolkit`); sparsification:
            the confidence curve (with tta) - scenes with GT.
        outside_range: values far outside the scene's range (:func:`outside_range`).
        unscored: why a scene with GT has no figures.
        published: the published source's path; study: a study's record.
        disparity, confidence, toolkit_scores: (H, W) arrays and
            [toolkit.Score] for the figures (:data:`ARRAY_FIELDS`).
    """

    scene: str
    weights: str | None = None
    runtime_s: float = float("nan")
    shape: list | None = None
    input_y_order: str | None = None
    tta: list | None = None
    metrics: dict | None = None
    masks: dict | None = None
    toolkit: dict | None = None
    toolkit_names: dict | None = None
    sparsification: dict | None = None
    outside_range: dict | None = None
    unscored: str | None = None
    published: str | None = None
    study: dict | None = None
    disparity: np.ndarray | None = dataclasses.field(default=None, repr=False)
    confidence: np.ndarray | None = dataclasses.field(default=None, repr=False)
    toolkit_scores: list | None = dataclasses.field(default=None, repr=False)

    def to_json(self) -> dict:
        """metrics.json's record: every field that is set, less the arrays
        (``tta`` always on a predicted map: null means one prediction)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name not in ARRAY_FIELDS and (getattr(self, f.name) is not None
                                                   or (f.name == "tta" and self.shape))}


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


def evaluate_light_field(model: keras.Model, lf: LightField, out_dir, batch_size: int = DEFAULT_BATCH,
                         progress: bool = True, symmetries=None, extra_runtime_s: float = 0.0,
                         title: str = "", formats=()) -> SceneResult:
    """Predict one light field and write ``disp_maps/<scene>.pfm``,
    ``runtimes/<scene>.txt``, ``figures/<scene>.png`` and, with symmetries,
    ``confidence/<scene>.pfm`` under ``out_dir``.

    Args:
        model: an EPI-ORM model (best through :func:`inference.inference_model`).
        lf: the light field.
        out_dir: output folder.
        batch_size: model batch.
        progress: a progress bar.
        symmetries: None, or test-time symmetries (:func:`inference.predict_maps`).
        extra_runtime_s: seconds spent on the scene before (test-time
            adaptation), counted in its runtime as the benchmark requires.
        title: the figure's title.
        formats: map files besides the PFM (:data:`map_files.MAP_FORMATS`).

    Returns:
        The :class:`SceneResult`, its arrays set (confidence with symmetries).
    """
    out_dir = Path(out_dir)
    patch = config_from_model(model).patch
    start = time.perf_counter()
    stacks = epi.stacks_from_light_field(lf, patch)
    disp, spread = predict_maps(model, stacks, batch_size=batch_size, progress=progress,
                                symmetries=symmetries)
    confidence = None if spread is None else confidence_of(spread)
    runtime = time.perf_counter() - start + extra_runtime_s
    kinds = ("pfm", *(f for f in formats if f != "pfm"))
    lo, hi = scene_range(lf, disp)
    map_files.write_map(out_dir, lf.name, disp, lo, hi, kinds)
    write_atomic(out_dir / "runtimes" / f"{lf.name}.txt", f"{runtime:.6f}\n".encode())
    if confidence is not None:
        map_files.write_map(out_dir, lf.name, confidence, 0.0, 1.0, kinds,
                            what="confidence in (0, 1]", base="confidence")
    names = None if symmetries is None else [symmetry.symmetry_name(s) for s in symmetries]
    result = SceneResult(lf.name, runtime_s=runtime, shape=list(disp.shape),
                         input_y_order=patch.input_y_order, tta=names,
                         outside_range=outside_range(disp, lf), disparity=disp,
                         confidence=confidence)
    if lf.gt_disp is not None and min(disp.shape) <= 2 * hci.EVAL_BORDER:
        result.unscored = (f"{disp.shape[0]}x{disp.shape[1]} leaves no pixel inside the "
                           f"benchmark's {hci.EVAL_BORDER}-pixel border")
    elif lf.gt_disp is not None:
        result = dataclasses.replace(result, **score_map(disp, lf))
        if confidence is not None:
            result.sparsification = metrics.sparsification(disp, lf.gt_disp, confidence)
    figure = scene_figure(lf, disp, result.metrics, confidence, title,
                          scored=result.metrics is not None)
    write_atomic(out_dir / "figures" / f"{lf.name}.png", figure_png(figure))
    return result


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


def scene_range(lf: LightField, disp: np.ndarray) -> tuple[float, float]:
    """The range a map's files are coloured over: the scene's parameters.cfg
    disp_min..disp_max, else :func:`display_range`."""
    if lf.params.disp_min is not None and lf.params.disp_max is not None:
        return float(lf.params.disp_min), float(lf.params.disp_max)
    return display_range(lf, disp)


def display_range(lf: LightField, disp: np.ndarray) -> tuple[float, float]:
    """Colour range of a disparity figure: the GT's range, else the map's 1-99th percentile."""
    if lf.gt_disp is not None:
        return float(np.nanmin(lf.gt_disp)), float(np.nanmax(lf.gt_disp))
    finite = disp[np.isfinite(disp)]
    if not finite.size:
        return -1.0, 1.0
    lo, hi = np.percentile(finite, [1, 99])
    return float(lo), float(hi)


RANGE_MARGIN = 0.5
"""Pixels of a map more than this (px) outside its scene's disp_min..disp_max are counted."""


def outside_range(disp: np.ndarray, lf: LightField) -> dict | None:
    """``{"pixels", "share_pct", "disp_min", "disp_max", "margin"}``: the map's
    values more than :data:`RANGE_MARGIN` outside the scene's parameters.cfg
    range (a scene without one: None)."""
    lo, hi = lf.params.disp_min, lf.params.disp_max
    if lo is None or hi is None:
        return None
    with np.errstate(invalid="ignore"):
        count = int(np.sum((disp < lo - RANGE_MARGIN) | (disp > hi + RANGE_MARGIN)))
    return {"pixels": count, "share_pct": 100.0 * count / disp.size, "disp_min": lo,
            "disp_max": hi, "margin": RANGE_MARGIN}


def score_map(disp: np.ndarray, lf: LightField) -> dict:
    """A map's figures against ``lf``'s GT: the :class:`SceneResult` fields
    ``metrics``, ``masks``, ``toolkit``, ``toolkit_names`` and ``toolkit_scores``."""
    scores = toolkit.scene_scores(disp, lf.gt_disp, lf.name, lf.params,
                                  toolkit.read_masks(lf.path) if lf.path else {})
    return {"metrics": metrics.compute_metrics(disp, lf.gt_disp),
            "masks": {name: metrics.compute_metrics(disp, lf.gt_disp, mask=mask)
                      for name, mask in sorted(lf.masks.items())},
            "toolkit": {score.id: score.value for score in scores},
            "toolkit_names": {score.id: score.name for score in scores},
            "toolkit_scores": scores}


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


def _means_by_weights(results: list) -> dict:
    """``{weights label (None if unlabelled): (scored scenes, {key: mean})}`` over
    the :class:`SceneResult` s that have metrics, labels in order of appearance."""
    means = {}
    for label in dict.fromkeys(r.weights for r in results):
        scored = [r.metrics for r in results if r.metrics and r.weights == label]
        if scored:
            means[label] = (len(scored), {key: float(np.mean([m[key] for m in scored]))
                                          for key in metrics.HCI_KEYS})
    return means


def write_metrics(results: list, path, weights: list | None = None) -> None:
    """Write strict JSON (NaN as null) of :class:`SceneResult` s (``scenes``),
    their ``mean`` over scored scenes per weights label, and the ``weights``
    descriptions, atomically."""
    summary = {}
    if weights is not None:
        summary["weights"] = weights
    summary["scenes"] = [r.to_json() for r in results]
    labels = list(dict.fromkeys(r.weights for r in results))
    means = {label: values for label, (_, values) in _means_by_weights(results).items()}
    if means:
        summary["mean"] = means[labels[0]] if len(labels) == 1 else means
    write_atomic(Path(path), json.dumps(_strict(summary), indent=2, allow_nan=False).encode())


def _strict(value):
    """``value`` with NaN/inf floats (a metric of an empty mask) as None: strict JSON."""
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def format_table(results: list) -> str:
    """Per-scene BadPix 0.07/0.03/0.01 and MSE*100, one row per scene and
    weights file (``"weights"`` label), the paper's row after each scene, and
    the mean per weights file over scored scenes."""
    labels = list(dict.fromkeys(r.weights or "-" for r in results))
    wide = max([len("weights")] + [len(label) for label in labels])
    header = (f"{'scene':<14}{'weights':<{wide + 2}}{'input_y':<14}{'BP0.07':>9}{'BP0.03':>9}"
              f"{'BP0.01':>9}{'MSE*100':>9}{'time s':>9}")
    lines = [header, "-" * len(header)]
    scenes = list(dict.fromkeys(r.scene for r in results))
    for scene in scenes:
        for r in (r for r in results if r.scene == scene):
            if r.metrics:
                figures = "".join(f"{r.metrics[k]:>9.3f}" for k in metrics.HCI_KEYS)
            else:
                figures = f"{'too small' if r.unscored else 'no GT':>9}{'':>27}"
            lines.append(f"{scene:<14}{r.weights or '-':<{wide + 2}}"
                         f"{r.input_y_order or '-':<14}{figures}{r.runtime_s:>9.1f}")
            if r.sparsification:
                lines.extend(_sparsification_lines(r.sparsification))
        paper = hci.PAPER_RESULTS.get(scene, {}).get("EPI-ORM")
        if paper:
            lines.append(f"{scene:<14}{'paper EPI-ORM':<{wide + 2}}{'':<14}{paper[0]:>9.3f}"
                         f"{'-':>9}{'-':>9}{paper[1]:>9.3f}")
    for label, (count, means) in _means_by_weights(results).items():
        if count > 1:
            lines.append(f"{'mean':<14}{label or '-':<{wide + 2}}{'':<14}"
                         + "".join(f"{means[k]:>9.3f}" for k in metrics.HCI_KEYS))
    return "\n".join(lines)


def toolkit_table(results: list) -> str:
    """Per scene with GT, every toolkit metric (a row each, under its
    toolkit name and id) for every method (a column each); "" when none."""
    blocks = []
    for scene in dict.fromkeys(r.scene for r in results):
        rows = [r for r in results if r.scene == scene and r.toolkit]
        if not rows:
            continue
        names = {}
        for r in rows:
            names.update(r.toolkit_names)
        labels = [r.weights or "-" for r in rows]
        wide = max(len(n) + len(i) + 3 for i, n in names.items())
        col = max(12, *(len(label) + 2 for label in labels))
        lines = [f"{scene}: the evaluation toolkit's metrics",
                 f"{'metric (id)':<{wide}}" + "".join(f"{label:>{col}}" for label in labels)]
        for key, name in names.items():
            cells = "".join(f"{r.toolkit.get(key, float('nan')):>{col}.3f}" for r in rows)
            lines.append(f"{f'{name} ({key})':<{wide}}{cells}")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _sparsification_lines(curve: dict) -> list[str]:
    """The table's lines for a sparsification curve (:func:`metrics.sparsification`)."""
    shares = " / ".join(f"{round(100 * f)}" for f in curve["fractions"])
    lines = [f"  most confident {shares} % of pixels:"]
    for key, name in (("badpix_0.07", "BadPix 0.07"), ("mse_x100", "MSE*100")):
        values = " / ".join(f"{v:.2f}" if key.startswith("badpix") else f"{v:.3f}"
                            for v in curve[key])
        lines.append(f"    {name:<12}{values}   (AUSE {curve[f'ause_{key}']:.3f})")
    return lines
