"""Inference: the network to predict with (:func:`inference_model`, BN folded)
and the two prediction functions, of patch pairs (:func:`predict_patches`) and
of a map or a region of one (:func:`predict_maps`), each with or without the
test-time symmetries. Patches are cut in the model's own view order
(``ModelConfig.input_y_order``).
"""

from __future__ import annotations

import concurrent.futures
import sys
import time
from collections.abc import Mapping

import keras
import numpy as np

from . import epi, symmetry
from .config import TRAINING_ORDER, EvaluateConfig
from .progress import PROGRESS_EVERY_S, duration
from .model import EPIORM, batch_norm_layers, config_from_model, has_batch_norm

OUTPUT_BN_NAMES = ("S3_BN_last_3", "S_3_BN_last", "S_3_BN_last_")
"""The BN nearest each output, kept unfolded under bf16: its folded bias,
rounded to bf16, would shift every pixel of the output by the same error."""

DEFAULT_BATCH = EvaluateConfig.batch_size


CONFIDENCE_SCALE = 0.07
"""The spread (px) at which :func:`confidence` is 0.5: BadPix's threshold."""


def confidence(spread: np.ndarray) -> np.ndarray:
    """Per-pixel confidence ``s / (s + spread)`` of the symmetric copies'
    spread (max - min), ``s`` = :data:`CONFIDENCE_SCALE`: 1 where the copies
    agree, where their median is accurate (RESULTS.md, "Confidence").

    Returns:
        float32 of ``spread.shape``, in (0, 1]; NaN where ``spread`` is.
    """
    return (CONFIDENCE_SCALE / (CONFIDENCE_SCALE + spread)).astype(np.float32)


def predict_maps(model: keras.Model, stacks: epi.EPIStacks, batch_size: int = DEFAULT_BATCH,
                 chunk_size: int | None = None, progress: bool = True,
                 region=None, symmetries=None) -> tuple[np.ndarray, np.ndarray | None]:
    """The disparity of every pixel and, with symmetries, its confidence.

    The next chunk's patches are cut in a thread while the model runs.

    Args:
        model: an :class:`EPIORM` (the last output is used), best through
            :func:`inference_model`.
        stacks: :class:`epi.EPIStacks` of the light field, in the model's order.
        batch_size: model batch.
        chunk_size: pixels per chunk (default ``8 * batch_size``).
        progress: a progress bar on a terminal, an estimate otherwise.
        region: optional (y0, y1, x0, x1); pixels outside stay NaN.
        symmetries: None, or test-time symmetries (:func:`predict_patches`):
            each pixel the median of its copies.

    Returns:
        (disparity, spread): float32 (H, W); spread, the max - min of each
        pixel's copies (:func:`confidence` of it), None without symmetries.

    Raises:
        ValueError: the stacks' view order is not the model's.
    """
    order = config_from_model(model).input_y_order
    if stacks.input_y_order != order:
        raise ValueError(f"the stacks are cut {stacks.input_y_order}, the model reads {order}")
    chunk_size = chunk_size or 8 * batch_size
    height, width = stacks.shape
    out = np.full((height, width), np.nan, dtype=np.float32)
    spread = None if symmetries is None else np.full_like(out, np.nan)
    chunks = list(epi.iter_pixel_chunks((height, width), chunk_size, region))
    total = sum(len(c[0]) for c in chunks)
    bar = keras.utils.Progbar(total) if progress and sys.stdout.isatty() else None
    start = last = time.perf_counter()
    done = 0
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(epi.cut_patch_pairs, stacks, *chunks[0]) if chunks else None
        for i, (ys, xs) in enumerate(chunks):
            px, py = pending.result()
            if i + 1 < len(chunks):
                pending = pool.submit(epi.cut_patch_pairs, stacks, *chunks[i + 1])
            preds = predict_patches(model, px, py, batch_size, symmetries)
            if symmetries is None:
                out[ys, xs] = preds
            else:
                out[ys, xs] = np.median(preds, axis=0)
                spread[ys, xs] = preds.max(axis=0) - preds.min(axis=0)
            done += len(ys)
            now = time.perf_counter()
            if bar is not None:
                bar.add(len(ys))
            elif progress and (i == 0 or now - last >= PROGRESS_EVERY_S) and done < total:
                rate = done / (now - start)          # redirected: a line at least every minute
                print(f"  {done:,}/{total:,} pixels  {rate:,.0f}/s  elapsed "
                      f"{duration(now - start)}  left ~{duration((total - done) / rate)}",
                      flush=True)
                last = now
    return out, spread


def predict_patches(model: keras.Model, px: np.ndarray, py: np.ndarray, batch_size: int,
                    symmetries=None) -> np.ndarray:
    """Disparities of patch pairs, ``batch_size`` at a time.

    Args:
        model: an EPI-ORM model (the last output is used).
        px, py: float32 (N, V, width, C) patches, ``py`` in the model's view order.
        batch_size: model batch; a short last batch is edge-padded to it, so
            that the model is traced once.
        symmetries: None (the original's test), or :data:`symmetry.SYMMETRIES`
            entries (``--tta``): a prediction per symmetric copy.

    Returns:
        float32 (N,) without symmetries; (len(symmetries), N) with them, a row
        per copy (``--tta`` takes their median, not their mean: RESULTS.md).

    Raises:
        ValueError: an empty symmetry list, or one that is not a SYMMETRIES entry.
    """
    if symmetries is None:
        return _predict_padded(model, px, py, batch_size)
    symmetries = [tuple(bool(flag) for flag in s) for s in symmetries]
    unknown = [s for s in symmetries if s not in symmetry.SYMMETRIES]
    if not symmetries or unknown:
        raise ValueError(f"symmetries must be a non-empty sequence of symmetry.SYMMETRIES "
                         f"entries (mirror, flip, transpose), got {symmetries}")
    # The symmetries act on the training order; reversing the view axis
    # converts between the two orders both ways.
    reverse = config_from_model(model).input_y_order != TRAINING_ORDER
    py = py[:, ::-1] if reverse else py
    preds = np.empty((len(symmetries), len(px)), np.float32)
    for k, flags in enumerate(symmetries):
        sx, sy = symmetry.apply_symmetry(px, py, flags)
        sy = sy[:, ::-1] if reverse else sy
        preds[k] = _predict_padded(model, np.ascontiguousarray(sx), np.ascontiguousarray(sy),
                                   batch_size)
    return preds


def _predict_padded(model: keras.Model, px: np.ndarray, py: np.ndarray,
                    batch_size: int) -> np.ndarray:
    """:func:`predict_patches` of the pairs as given (``predict_on_batch``:
    ``predict`` builds a dataset per call, slower)."""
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


def inference_model(model: keras.Model, fold: bool = True, dtype: str | None = None) -> keras.Model:
    """A copy of an :class:`EPIORM` to predict with: BN folded
    (:func:`fold_batch_norm`; the same outputs to rounding, faster) unless
    ``fold`` is False, computing in the policy ``dtype`` (None: the model's)."""
    if fold and has_batch_norm(model):
        return fold_batch_norm(model, dtype=dtype)
    rebuilt = type(model).from_config({**model.get_config(), "dtype": dtype or model.policy})
    rebuilt.set_weights(model.get_weights())
    return rebuilt


def batch_norm_mode(model: EPIORM) -> dict:
    """``{BN name: mode}`` (:data:`model.BN_MODES`) of ``model``'s BN layers
    and of those its ``batch_norm`` lists as folded."""
    modes = model.batch_norm
    found = dict(modes) if isinstance(modes, Mapping) else {}
    for layer in batch_norm_layers(model):
        found.setdefault(layer.name, modes if isinstance(modes, str) else "layer")
    return found


def fold_batch_norm(model: keras.Model, keep=None, dtype: str | None = None) -> keras.Model:
    """An inference-only copy of ``model`` with each BN folded into the
    convolution before it: ``W' = W * s``, ``b' = (b - mean) * s + beta``,
    ``s = gamma / sqrt(var + eps)`` in float64, two memory-bound passes per
    block fewer.

    Args:
        model: an :class:`EPIORM` with BN layers.
        keep: BN layer names left as they are; None: :data:`OUTPUT_BN_NAMES`
            under a 16-bit policy, none under float32.
        dtype: the copy's dtype policy; None: ``model``'s.

    Returns:
        A model of the same inputs, outputs and layer names, less the folded BN.

    Raises:
        ValueError: no BN; ``keep`` names a missing layer; a BN not after a Conv2D.
    """
    if not has_batch_norm(model):
        raise ValueError(f"model {model.name!r} has no BatchNormalization layers to fold")
    dtype = dtype or model.policy
    names = {layer.name for layer in model.layers}
    if keep is None:
        sixteen_bit = keras.dtype_policies.get(dtype).compute_dtype in ("bfloat16", "float16")
        keep = [name for name in OUTPUT_BN_NAMES if name in names] if sixteen_bit else []
    keep = set(keep)
    unknown = keep - names
    if unknown:
        raise ValueError(f"keep names BN layers that the model lacks: {sorted(unknown)}")
    # The layer whose output each BN layer normalises, matched by tensor identity.
    producers = {id(layer.output): layer for layer in model.layers
                 if not isinstance(layer, keras.layers.InputLayer)}
    folded_bns = {}
    for layer in model.layers:
        if isinstance(layer, keras.layers.BatchNormalization) and layer.name not in keep:
            conv = producers.get(id(layer.input))
            if not isinstance(conv, keras.layers.Conv2D):
                raise ValueError(f"BN layer {layer.name!r} does not follow a Conv2D "
                                 f"({getattr(conv, 'name', None)!r}): cannot fold")
            folded_bns[conv.name] = layer
    modes = batch_norm_mode(model)          # BN already folded in ``model`` stays folded
    modes.update({bn.name: "folded" for bn in folded_bns.values()})
    folded = EPIORM(**config_from_model(model).to_dict(), batch_norm=modes, dtype=dtype)
    for layer in folded.layers:
        if not layer.weights:
            continue
        source = model.get_layer(layer.name)
        if layer.name not in folded_bns:
            layer.set_weights(source.get_weights())
            continue
        bn = folded_bns[layer.name]
        kernel, bias = (np.asarray(w, dtype=np.float64) for w in source.get_weights())
        gamma, beta, mean, var = (keras.ops.convert_to_numpy(w).astype(np.float64) for w in (
            bn.gamma, bn.beta, bn.moving_mean, bn.moving_variance))
        scale = gamma / np.sqrt(var + bn.epsilon)
        layer.set_weights([(kernel * scale).astype(np.float32),
                           ((bias - mean) * scale + beta).astype(np.float32)])
    return folded
