"""Full-resolution disparity maps, HCI submission files, metrics and figures.

One patch pair per pixel (ORIGINAL.md "Test"), cut by
:func:`epi.cut_patch_pairs` in chunks, so memory stays bounded; border pixels
use edge padding, so the map is the full H x W (the original left the 14-pixel
border out).
"""

from __future__ import annotations

import concurrent.futures
import json
import time
from pathlib import Path

import keras
import numpy as np

from . import epi, metrics
from .io import LightField, write_atomic, write_pfm
from .model import (batch_norm_mode, build_model, config_from_model, fold_batch_norm,
                    has_batch_norm)

# Model batch for full-map prediction: 512 keeps a 512x512 scene under 2 GB peak RSS in fp32
# (1024 peaked at 2.22 GiB for the same speed; benchmarks/RESULTS.md).
DEFAULT_BATCH = 512


def predict_disparity(model: keras.Model, stacks: epi.EPIStacks, batch_size: int = DEFAULT_BATCH,
                      chunk_size: int | None = None, progress: bool = True,
                      region=None) -> np.ndarray:
    """Predict the disparity of every pixel.

    The next chunk's patches are cut in a worker thread while the model runs
    on the current one, keeping the data pipeline off the critical path.
    Batches go through ``predict_on_batch`` (``predict`` rebuilds a dataset
    pipeline per call: ~15% slower here, benchmarks/RESULTS.md); a short last
    batch is padded to ``batch_size`` so that the model is traced only once.
    Pass the model through :func:`inference_model` first for speed.

    Args:
        model: EPI-ORM model (single or three outputs; the last is used).
        stacks: :class:`epi.EPIStacks` of the light field.
        batch_size: model batch size.
        chunk_size: pixels per chunk (default ``8 * batch_size``).
        progress: show a Keras progress bar.
        region: optional (y0, y1, x0, x1); pixels outside stay NaN.

    Returns:
        float32 (H, W) disparity map.
    """
    chunk_size = chunk_size or 8 * batch_size
    height, width = stacks.shape
    out = np.full((height, width), np.nan, dtype=np.float32)
    chunks = list(epi.iter_pixel_chunks((height, width), chunk_size, region))
    bar = keras.utils.Progbar(sum(len(c[0]) for c in chunks)) if progress else None
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(epi.cut_patch_pairs, stacks, *chunks[0]) if chunks else None
        for i, (ys, xs) in enumerate(chunks):
            px, py = pending.result()
            if i + 1 < len(chunks):
                pending = pool.submit(epi.cut_patch_pairs, stacks, *chunks[i + 1])
            out[ys, xs] = predict_batches(model, px, py, batch_size)
            if bar is not None:
                bar.add(len(ys))
    return out


def predict_batches(model: keras.Model, px: np.ndarray, py: np.ndarray,
                    batch_size: int) -> np.ndarray:
    """Disparities of patch pairs, ``batch_size`` at a time.

    Args:
        model: EPI-ORM model (single or three outputs; the last is used).
        px, py: float32 (N, n_views, width, C) horizontal / vertical patches.
        batch_size: model batch; a shorter last batch is edge-padded to it.

    Returns:
        float32 (N,) disparities.
    """
    out = np.empty(len(px), dtype=np.float32)
    for start in range(0, len(px), batch_size):
        bx, by = px[start:start + batch_size], py[start:start + batch_size]
        n = len(bx)
        if n < batch_size:
            pad = ((0, batch_size - n),) + ((0, 0),) * (bx.ndim - 1)
            bx, by = np.pad(bx, pad, mode="edge"), np.pad(by, pad, mode="edge")
        pred = model.predict_on_batch([bx, by])
        if isinstance(pred, (list, tuple)):
            pred = pred[-1]
        out[start:start + n] = np.asarray(pred, dtype=np.float32).reshape(-1)[:n]
    return out


def colourise(disp: np.ndarray, vmin: float, vmax: float, cmap: str = "viridis") -> np.ndarray:
    """uint8 (H, W, 3) colour-mapped disparity; NaN shown black."""
    from matplotlib import colormaps

    scaled = (np.asarray(disp, dtype=np.float64) - vmin) / max(vmax - vmin, 1e-9)
    rgb = colormaps[cmap](np.clip(np.nan_to_num(scaled), 0, 1))[..., :3]
    rgb[~np.isfinite(disp)] = 0
    return (rgb * 255).round().astype(np.uint8)


def badpix_map(disp: np.ndarray, gt: np.ndarray, centre: np.ndarray,
               threshold: float = 0.07, border: int = metrics.EVAL_BORDER) -> np.ndarray:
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
                         progress: bool = True) -> dict:
    """Predict one light field and write its outputs under ``out_dir``.

    Writes ``disp_maps/<scene>.pfm`` (HCI submission format, full H x W),
    ``runtimes/<scene>.txt`` (seconds), ``figures/<scene>_disp.png`` and, with
    GT, ``figures/<scene>_badpix007.png`` and the metrics (with per-mask
    figures for every ``mask_*_lowres.png``).

    Returns:
        ``{"scene", "runtime_s", "shape", and with GT "metrics", "masks"}``.
    """
    out_dir = Path(out_dir)
    cfg = config_from_model(model)
    start = time.perf_counter()
    stacks = epi.stacks_from_light_field(lf, cfg.patch)
    disp = predict_disparity(model, stacks, batch_size=batch_size, progress=progress)
    runtime = time.perf_counter() - start
    write_pfm(out_dir / "disp_maps" / f"{lf.name}.pfm", disp)
    write_atomic(out_dir / "runtimes" / f"{lf.name}.txt", f"{runtime:.6f}\n".encode())
    if lf.gt_disp is not None:
        lo, hi = float(np.nanmin(lf.gt_disp)), float(np.nanmax(lf.gt_disp))
    else:
        lo, hi = (float(v) for v in np.nanpercentile(disp, [1, 99]))
    _write_png(out_dir / "figures" / f"{lf.name}_disp.png", colourise(disp, lo, hi))
    result = {"scene": lf.name, "runtime_s": runtime, "shape": list(disp.shape)}
    if lf.gt_disp is not None:
        result["metrics"] = metrics.compute_metrics(disp, lf.gt_disp)
        result["masks"] = {name: metrics.compute_metrics(disp, lf.gt_disp, mask=mask)
                           for name, mask in sorted(lf.masks.items())}
        _write_png(out_dir / "figures" / f"{lf.name}_badpix007.png",
                   badpix_map(disp, lf.gt_disp, lf.centre))
    result["disparity"] = disp
    return result


def write_metrics(results: list, path) -> None:
    """All scenes' figures (no arrays) as JSON, atomically."""
    clean = [{k: v for k, v in r.items() if k != "disparity"} for r in results]
    scored = [r["metrics"] for r in clean if "metrics" in r]
    summary = {"scenes": clean}
    if scored:
        summary["mean"] = {key: float(np.mean([m[key] for m in scored]))
                           for key in ("badpix_0.07", "badpix_0.03", "badpix_0.01", "mse_x100")}
    write_atomic(Path(path), json.dumps(summary, indent=2).encode())


def format_table(results: list) -> str:
    """Per-scene BadPix 0.07/0.03/0.01 and MSE*100, their mean, and the paper's numbers."""
    header = (f"{'scene':<14}{'BP0.07':>9}{'BP0.03':>9}{'BP0.01':>9}{'MSE*100':>9}{'time s':>9}"
              f"   {'paper BP0.07':>12}{'paper MSE':>10}")
    lines = [header, "-" * len(header)]
    scored = []
    for r in results:
        paper = metrics.PAPER_RESULTS.get(r["scene"], {}).get("EPI-ORM")
        paper_txt = f"{paper[0]:>12.3f}{paper[1]:>10.3f}" if paper else f"{'-':>12}{'-':>10}"
        if "metrics" in r:
            m = r["metrics"]
            scored.append(m)
            figures = (f"{m['badpix_0.07']:>9.3f}{m['badpix_0.03']:>9.3f}{m['badpix_0.01']:>9.3f}"
                       f"{m['mse_x100']:>9.3f}")
        else:
            figures = f"{'no GT':>9}{'':>27}"
        lines.append(f"{r['scene']:<14}{figures}{r['runtime_s']:>9.1f}   {paper_txt}")
    if len(scored) > 1:
        means = [np.mean([m[k] for m in scored]) for k in
                 ("badpix_0.07", "badpix_0.03", "badpix_0.01", "mse_x100")]
        lines.append(f"{'mean':<14}" + "".join(f"{v:>9.3f}" for v in means))
    return "\n".join(lines)


def inference_model(model: keras.Model, fold: bool = True) -> keras.Model:
    """The network to predict with, under the current dtype policy (set by
    :func:`runtime.set_precision`, e.g. "bf16").

    Args:
        model: a model from :func:`build_model` (trained weights; any policy).
        fold: fold BN into the convolution before it
            (:func:`model.fold_batch_norm`; under bf16 the merge block's BN is
            kept): the same outputs to float rounding, ~1.1x faster in fp32
            and ~2x in bf16 on this project's CPU (benchmarks/RESULTS.md).
            False: the same graph, weights copied.

    Returns:
        A new model; ``model`` is left as it is.
    """
    if fold and has_batch_norm(model):
        return fold_batch_norm(model)
    rebuilt = build_model(config_from_model(model), batch_norm=batch_norm_mode(model))
    rebuilt.set_weights(model.get_weights())
    return rebuilt
