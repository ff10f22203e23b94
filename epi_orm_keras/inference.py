"""Inference: the network to predict with and the one prediction path.

Training, validation, pseudo-labelling, test-time adaptation, evaluate.py and
the benchmarks predict through :func:`predict_batches` (patch pairs) or
:func:`predict_disparity` (a full map), optionally with test-time symmetries
(the median of the 8 symmetric copies, ``--tta``). The network they run is
:func:`inference_model`: BN folded into the convolution before it
(:func:`fold_batch_norm`). It imports nothing of training: the BN statistics
it folds are those the weights file holds (recomputed during training by
:mod:`epi_orm_keras.validation`).
"""

from __future__ import annotations

import concurrent.futures
import sys
import time
from collections.abc import Mapping

import keras
import numpy as np

from . import epi, symmetry
from .config import TRAINING_ORDER, EvaluateConfig, check_input_y_order
from .model import EPIORM, batch_norm_layers, config_from_model, has_batch_norm

OUTPUT_BN_NAMES = ("S3_BN_last_3", "S_3_BN_last", "S_3_BN_last_")
"""The BN nearest each output (merge block; auxiliary heads). Under bf16
:func:`fold_batch_norm` keeps them by default: their folded bias, rounded to
bf16, would shift every pixel of the output by the same error."""


DEFAULT_BATCH = EvaluateConfig.batch_size
"""Model batch for full-map prediction (its home and reason: :class:`config.EvaluateConfig`)."""


CONFIDENCE_SCALE = 0.07
"""The spread (px) at which :func:`tta_confidence` is 0.5: BadPix's threshold."""


def tta_confidence(predictions: np.ndarray) -> np.ndarray:
    """Per-pixel confidence from the spread of the symmetric predictions.

    ``c = s / (s + spread)`` with ``spread = max - min`` over the copies and
    ``s`` = :data:`CONFIDENCE_SCALE`: 1 where the copies agree, 0.5 where they
    span one BadPix threshold. Where the copies agree their median is
    accurate (the ranking measured in RESULTS.md, "Confidence").

    Args:
        predictions: (K, ...) the predictions of the K symmetric copies.

    Returns:
        float32 of ``predictions.shape[1:]``, in (0, 1].
    """
    spread = predictions.max(axis=0) - predictions.min(axis=0)
    return (CONFIDENCE_SCALE / (CONFIDENCE_SCALE + spread)).astype(np.float32)


def predict_disparity(model: keras.Model, stacks: epi.EPIStacks, batch_size: int = DEFAULT_BATCH,
                      chunk_size: int | None = None, progress: bool = True,
                      region=None, symmetries=None) -> np.ndarray:
    """:func:`predict_maps`' disparity alone (same arguments)."""
    return predict_maps(model, stacks, batch_size, chunk_size, progress, region, symmetries)[0]


def predict_maps(model: keras.Model, stacks: epi.EPIStacks, batch_size: int = DEFAULT_BATCH,
                 chunk_size: int | None = None, progress: bool = True,
                 region=None, symmetries=None) -> tuple[np.ndarray, np.ndarray | None]:
    """Predict the disparity of every pixel, and with symmetries its confidence.

    The next chunk's patches are cut in a worker thread while the model runs
    on the current one, keeping the data pipeline off the critical path.
    Batches go through ``predict_on_batch`` (``predict`` rebuilds a dataset
    pipeline per call, slower: benchmarks/RESULTS.md); a short last
    batch is padded to ``batch_size`` so that the model is traced only once.
    Pass the model through :func:`inference_model` first for speed.

    Args:
        model: EPI-ORM model (single or three outputs; the last is used).
        stacks: :class:`epi.EPIStacks` of the light field.
        batch_size: model batch size.
        chunk_size: pixels per chunk (default ``8 * batch_size``).
        progress: show a Keras progress bar.
        region: optional (y0, y1, x0, x1); pixels outside stay NaN.
        symmetries: test-time augmentation (:func:`predict_batches`); None: off.

    Returns:
        (disparity, confidence): float32 (H, W) maps; confidence
        (:func:`tta_confidence`) only with ``symmetries``, else None.
    """
    chunk_size = chunk_size or 8 * batch_size
    height, width = stacks.shape
    out = np.full((height, width), np.nan, dtype=np.float32)
    confidence = None if symmetries is None else np.full_like(out, np.nan)
    chunks = list(epi.iter_pixel_chunks((height, width), chunk_size, region))
    total = sum(len(c[0]) for c in chunks)
    bar = keras.utils.Progbar(total) if progress and sys.stdout.isatty() else None
    start = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(epi.cut_patch_pairs, stacks, *chunks[0]) if chunks else None
        for i, (ys, xs) in enumerate(chunks):
            px, py = pending.result()
            if i + 1 < len(chunks):
                pending = pool.submit(epi.cut_patch_pairs, stacks, *chunks[i + 1])
            if symmetries is None:
                out[ys, xs] = _predict_padded(model, px, py, batch_size)
            else:
                preds = symmetric_predictions(model, px, py, batch_size, symmetries,
                                              stacks.input_y_order)
                out[ys, xs] = np.median(preds, axis=0)
                confidence[ys, xs] = tta_confidence(preds)
            if bar is not None:
                bar.add(len(ys))
            elif progress and i == 0 and len(chunks) > 1:   # redirected: one estimate
                rate = len(ys) / (time.perf_counter() - start)
                print(f"  {rate:,.0f} pixels/s on the first {len(ys):,}: about "
                      f"{(total - len(ys)) / rate:,.0f} s left for this map", flush=True)
    return out, confidence


def predict_batches(model: keras.Model, px: np.ndarray, py: np.ndarray, batch_size: int,
                    symmetries=None, input_y_order: str = TRAINING_ORDER) -> np.ndarray:
    """Disparities of patch pairs, ``batch_size`` at a time.

    Args:
        model: EPI-ORM model (single or three outputs; the last is used).
        px, py: float32 (N, n_views, width, C) horizontal / vertical patches.
        batch_size: model batch; a shorter last batch is edge-padded to it.
        symmetries: None for the patches as given (the original's test); else
            test-time augmentation: the median of the predictions for these
            symmetric copies of every pair (a sequence of
            :data:`symmetry.SYMMETRIES` entries), each with the pixel's
            disparity (the median: the lower BadPix 0.07 of the two on the
            validation scenes, RESULTS.md).
        input_y_order: ``py``'s view order (the symmetries act on the
            training order; only used with ``symmetries``).

    Returns:
        float32 (N,) disparities.
    """
    if symmetries is None:
        return _predict_padded(model, px, py, batch_size)
    preds = symmetric_predictions(model, px, py, batch_size, symmetries, input_y_order)
    return np.median(preds, axis=0).astype(np.float32)


def symmetric_predictions(model: keras.Model, px: np.ndarray, py: np.ndarray, batch_size: int,
                          symmetries, input_y_order: str = TRAINING_ORDER) -> np.ndarray:
    """The model's disparity for each symmetric copy of each patch pair.

    Args:
        model, px, py, batch_size: as :func:`predict_batches`.
        symmetries: a non-empty sequence of :data:`symmetry.SYMMETRIES` entries.
        input_y_order: ``py``'s view order (the symmetries act on the training order).

    Returns:
        float32 (len(symmetries), N): row k the predictions for symmetry k.
    """
    symmetries = [tuple(bool(flag) for flag in s) for s in symmetries]
    unknown = [s for s in symmetries if s not in symmetry.SYMMETRIES]
    if not symmetries or unknown:
        raise ValueError(f"symmetries must be a non-empty sequence of symmetry.SYMMETRIES "
                         f"entries (mirror, flip, transpose), got {symmetries}")
    check_input_y_order(input_y_order)
    # Reversing the view axis converts between the two input_y orders both ways.
    reverse = input_y_order != TRAINING_ORDER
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
    """:func:`predict_batches` of the pairs as given."""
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
    """The network to predict with.

    Args:
        model: an :class:`~epi_orm_keras.model.EPIORM` (trained weights; any policy).
        fold: fold BN into the convolution before it
            (:func:`fold_batch_norm`; under bf16 the merge block's BN is
            kept): the same outputs to float rounding, faster, most of all
            in bf16 (benchmarks/RESULTS.md).
            False: the same graph, weights copied.
        dtype: the dtype policy to compute in (:func:`runtime.dtype_policy_name`,
            e.g. "mixed_bfloat16"); None: ``model``'s own.

    Returns:
        A new model; ``model`` is left as it is.
    """
    if fold and has_batch_norm(model):
        return fold_batch_norm(model, dtype=dtype)
    rebuilt = type(model).from_config({**model.get_config(), "dtype": dtype or model.policy})
    rebuilt.set_weights(model.get_weights())
    return rebuilt


def batch_norm_mode(model: EPIORM) -> dict:
    """``{BN name: mode}`` (:data:`model.BN_MODES`) that ``model`` was built
    with, read from the model itself: its BN layers, and the names its
    ``batch_norm`` mapping lists as folded."""
    modes = model.batch_norm
    found = dict(modes) if isinstance(modes, Mapping) else {}
    for layer in batch_norm_layers(model):
        found.setdefault(layer.name, modes if isinstance(modes, str) else "layer")
    return found


def fold_batch_norm(model: keras.Model, keep=None, dtype: str | None = None) -> keras.Model:
    """An inference-only copy of ``model`` with BN folded into the convolution
    before it.

    At inference BN is the per-channel affine map
    ``y = gamma * (z - mean) / sqrt(var + eps) + beta`` of the convolution's
    output ``z = W * x + b``, so it equals one convolution with
    ``W' = W * s`` and ``b' = (b - mean) * s + beta``, ``s = gamma / sqrt(var + eps)``
    (computed in float64). This removes two memory-bound passes per block
    (and, under ``mixed_bfloat16``, the BN's casts to float32 and back).

    Args:
        model: a model from :func:`build_model` with BN layers (any dtype policy).
        keep: names of BN layers to keep as they are. None: none under a
            float32 policy; :data:`OUTPUT_BN_NAMES` under a 16-bit one (why:
            :data:`OUTPUT_BN_NAMES`; the cotton figures are in benchmarks/RESULTS.md).
        dtype: the copy's dtype policy; None: ``model``'s.

    Returns:
        A model of the same inputs, outputs and layer names, less the folded
        BN layers. Not for training.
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
