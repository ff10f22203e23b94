"""Full-resolution disparity maps, HCI submission files, metrics and figures.

One patch pair per pixel and no post-processing, as the original's test, cut by
:func:`epi.cut_patch_pairs` in chunks, so memory stays bounded; border pixels
use edge padding, so the map is the full H x W (the original left the 14-pixel
border out).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import keras
import numpy as np

from . import epi, hci, metrics, symmetry
from .config import PatchConfig
from .formats import write_atomic, write_pfm
from .lightfield import LightField
from .inference import DEFAULT_BATCH, predict_disparity
from .model import config_from_model

def colourise(disp: np.ndarray, vmin: float, vmax: float, cmap: str = "viridis") -> np.ndarray:
    """uint8 (H, W, 3) colour-mapped disparity; NaN shown black."""
    from matplotlib import colormaps

    scaled = (np.asarray(disp, dtype=np.float64) - vmin) / max(vmax - vmin, 1e-9)
    rgb = colormaps[cmap](np.clip(np.nan_to_num(scaled), 0, 1))[..., :3]
    rgb[~np.isfinite(disp)] = 0
    return (rgb * 255).round().astype(np.uint8)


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


def _write_png(path: Path, image: np.ndarray) -> None:
    import imageio.v3 as iio

    write_atomic(path, iio.imwrite("<bytes>", image, extension=".png"))


def evaluate_light_field(model: keras.Model, lf: LightField, out_dir, batch_size: int = DEFAULT_BATCH,
                         progress: bool = True, patch: PatchConfig | None = None,
                         symmetries=None, extra_runtime_s: float = 0.0) -> dict:
    """Predict one light field and write its outputs under ``out_dir``.

    Writes ``disp_maps/<scene>.pfm`` (HCI submission format, full H x W),
    ``runtimes/<scene>.txt`` (seconds), ``figures/<scene>_disp.png`` and, with
    GT, ``figures/<scene>_badpix007.png`` and the metrics (with per-mask
    figures for every ``mask_*_lowres.png``).

    Args:
        model: EPI-ORM model (see :func:`inference.inference_model`).
        lf: the light field.
        out_dir: output folder.
        batch_size: model batch.
        progress: show a progress bar.
        patch: patch geometry and ``input_y`` view order the weights expect
            (``ModelConfig.patch`` from :func:`weights.load_model_file`);
            default: the model's geometry in the training order.
        symmetries: test-time augmentation (:func:`predict_batches`); None: off.
        extra_runtime_s: seconds spent on this scene before the prediction
            (test-time adaptation), counted in its runtime as the benchmark requires.

    Returns:
        ``{"scene", "runtime_s", "shape", "input_y_order", "tta" (the symmetries'
        names or None), "disparity", and with GT "metrics", "masks"}``.
    """
    out_dir = Path(out_dir)
    patch = patch or config_from_model(model).patch
    start = time.perf_counter()
    stacks = epi.stacks_from_light_field(lf, patch)
    disp = predict_disparity(model, stacks, batch_size=batch_size, progress=progress,
                             symmetries=symmetries)
    runtime = time.perf_counter() - start + extra_runtime_s
    write_pfm(out_dir / "disp_maps" / f"{lf.name}.pfm", disp)
    write_atomic(out_dir / "runtimes" / f"{lf.name}.txt", f"{runtime:.6f}\n".encode())
    lo, hi = display_range(lf, disp)
    _write_png(out_dir / "figures" / f"{lf.name}_disp.png", colourise(disp, lo, hi))
    names = None if symmetries is None else [symmetry.symmetry_name(s) for s in symmetries]
    result = {"scene": lf.name, "runtime_s": runtime, "shape": list(disp.shape),
              "input_y_order": patch.input_y_order, "tta": names}
    if lf.gt_disp is not None:
        result["metrics"] = metrics.compute_metrics(disp, lf.gt_disp)
        result["masks"] = {name: metrics.compute_metrics(disp, lf.gt_disp, mask=mask)
                           for name, mask in sorted(lf.masks.items())}
        _write_png(out_dir / "figures" / f"{lf.name}_badpix007.png",
                   badpix_map(disp, lf.gt_disp, lf.centre))
    result["disparity"] = disp
    return result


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
    """One PNG comparing several weights on one scene, written atomically.

    Row 0: the centre view and, where there is one, the GT disparity. Then one
    row per weights file: its disparity map (the GT's colour range, so rows
    compare) and its BadPix 0.07 error map (bad pixels red).

    Args:
        lf: the scene.
        entries: ``[(label, disparity (H, W), metrics dict or None), ...]``.
        path: output PNG.
    """
    import io as stdio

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
            text = f"BadPix 0.07 {scores['badpix_0.07']:.2f}" if scores else "BadPix 0.07"
            axes[row, 1].set_title(f"{label}: {text}")
    for ax in axes.ravel():
        ax.set_axis_off()
    fig.tight_layout()
    buffer = stdio.BytesIO()
    fig.savefig(buffer, format="png")
    write_atomic(Path(path), buffer.getvalue())


def _means_by_weights(results: list) -> dict:
    """``{weights label (None if unlabelled): (scored scenes, {key: mean})}`` over
    the results that have metrics, labels in order of appearance."""
    means = {}
    for label in dict.fromkeys(r.get("weights") for r in results):
        scored = [r["metrics"] for r in results if "metrics" in r and r.get("weights") == label]
        if scored:
            means[label] = (len(scored), {key: float(np.mean([m[key] for m in scored]))
                                          for key in metrics.HCI_KEYS})
    return means


def write_metrics(results: list, path, weights: list | None = None) -> None:
    """All scenes' figures (no arrays) as JSON, atomically.

    Args:
        results: dicts from :func:`evaluate_light_field`, each optionally with
            a ``"weights"`` label.
        path: output file.
        weights: optional descriptions of the weights files
            (``{"label", "path", "input_y_order", ...}``), stored as is.

    The file holds ``scenes`` (one entry per scene and weights file) and
    ``mean`` over the scored scenes (per weights label when there are several).
    Strict JSON: a figure that is not a number (an empty mask) is ``null``.
    """
    clean = [{k: v for k, v in r.items() if k != "disparity"} for r in results]
    summary = {}
    if weights is not None:
        summary["weights"] = weights
    summary["scenes"] = clean
    labels = list(dict.fromkeys(r.get("weights") for r in clean))
    means = {label: values for label, (_, values) in _means_by_weights(clean).items()}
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
    labels = list(dict.fromkeys(r.get("weights") or "-" for r in results))
    wide = max([len("weights")] + [len(label) for label in labels])
    header = (f"{'scene':<14}{'weights':<{wide + 2}}{'input_y':<14}{'BP0.07':>9}{'BP0.03':>9}"
              f"{'BP0.01':>9}{'MSE*100':>9}{'time s':>9}")
    lines = [header, "-" * len(header)]
    scenes = list(dict.fromkeys(r["scene"] for r in results))
    for scene in scenes:
        for r in (r for r in results if r["scene"] == scene):
            if "metrics" in r:
                m = r["metrics"]
                figures = "".join(f"{m[k]:>9.3f}" for k in metrics.HCI_KEYS)
            else:
                figures = f"{'no GT':>9}{'':>27}"
            lines.append(f"{scene:<14}{r.get('weights') or '-':<{wide + 2}}"
                         f"{r.get('input_y_order', '-'):<14}{figures}{r['runtime_s']:>9.1f}")
        paper = hci.PAPER_RESULTS.get(scene, {}).get("EPI-ORM")
        if paper:
            lines.append(f"{scene:<14}{'paper EPI-ORM':<{wide + 2}}{'':<14}{paper[0]:>9.3f}"
                         f"{'-':>9}{'-':>9}{paper[1]:>9.3f}")
    for label, (count, means) in _means_by_weights(results).items():
        if count > 1:
            lines.append(f"{'mean':<14}{label or '-':<{wide + 2}}{'':<14}"
                         + "".join(f"{means[k]:>9.3f}" for k in metrics.HCI_KEYS))
    return "\n".join(lines)
