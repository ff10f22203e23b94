"""Validation during training (paper Sec. 4.1): fixed held-out pixels scored
after every epoch, once the BN statistics are recomputed ("precise BN",
README "Deliberate deviations").
"""

from __future__ import annotations

import keras
import numpy as np

from . import metrics
from .config import MONITOR, MONITOR_METRIC, VAL_BATCH, val_key
from .metrics import finite
from .inference import predict_patches
from .model import batch_norm_layers
from .sampling import BN_STREAM, PatchDataset


def validation_pixels(val_scenes: list, n_pixels: int, border: int, seed: int):
    """Fixed validation pixels: per scene ``n_pixels`` (0: all) labelled
    centres drawn once inside the evaluation border and ``centre_rows``.

    Args:
        val_scenes: :attr:`cache.Cache.val`.

    Returns:
        [(scene, ys, xs)], int arrays (pixels,), one entry per scene.
    """
    rng = np.random.default_rng(seed + 7919)
    picks = []
    for scene in val_scenes:
        (level,) = scene.levels
        height, width = scene.shape
        low, high = scene.centre_rows or (0, height)
        ys, xs = np.mgrid[max(border, low):min(height - border, high), border:width - border]
        ys, xs = ys.ravel(), xs.ravel()
        finite = np.isfinite(level.label[ys, xs])
        ys, xs = ys[finite], xs[finite]
        if n_pixels and n_pixels < ys.size:
            sel = rng.choice(ys.size, n_pixels, replace=False)
            ys, xs = ys[sel], xs[sel]
        picks.append((scene, ys, xs))
    return picks


def source_errors(model: keras.Model, picks, batch_size: int = VAL_BATCH) -> dict:
    """``{scene name: prediction minus label at its validation pixels (pixels,)}``."""
    from .epi import cut_patch_pairs

    errors = {}
    for scene, ys, xs in picks:
        (level,) = scene.levels
        parts = []
        for start in range(0, ys.size, 8 * batch_size):
            y, x = ys[start:start + 8 * batch_size], xs[start:start + 8 * batch_size]
            px, py = cut_patch_pairs(level.stacks, y, x)
            parts.append(predict_patches(model, px, py, batch_size) - level.label[y, x])
        errors[scene.name] = np.concatenate(parts) if parts else np.zeros(0, np.float32)
    return errors


def validation_errors(model: keras.Model, picks, batch_size: int = VAL_BATCH) -> np.ndarray:
    """:func:`source_errors` of every scene, concatenated (pixels,)."""
    return np.concatenate(list(source_errors(model, picks, batch_size).values()))


def validation_logs(model: keras.Model, picks, batch_size: int = VAL_BATCH) -> dict:
    """Epoch-log entries of :data:`metrics.METRIC_KEYS`, pooled and, with
    several validation scenes, per scene (:func:`val_key`)."""
    per_scene = source_errors(model, picks, batch_size)
    pooled = {None: np.concatenate(list(per_scene.values()))}
    logs = {}
    for name, errors in {**pooled, **(per_scene if len(per_scene) > 1 else {})}.items():
        logs.update({val_key(key, name): float(value) for key, value in
                     metrics.summarise_errors(errors).items() if key in metrics.METRIC_KEYS})
    return logs


def monitor_choices(names) -> list:
    """The epoch-log keys that can pick ``best.keras`` for validation scenes ``names``."""
    names = list(names)
    return [MONITOR] + ([val_key(MONITOR_METRIC, name) for name in names]
                        if len(names) > 1 else [])


def recompute_batch_norm(model: keras.Model, batches) -> int:
    """Set every BN layer's moving statistics to the plain average of its batch
    statistics over ``batches``, the weights fixed ("precise BN", Wu & Johnson
    2021, Sec. 3).

    Why (its one home): the moving averages (momentum :data:`model.BN_MOMENTUM`,
    the original's) mix the last hundred or so steps' weights, which RMSprop
    moves enough that the inference network differs from the trained one.
    Batch n runs in training mode with momentum ``1 - 1/n``: every batch ends
    with weight 1/N.

    Args:
        model: a model with BatchNormalization layers.
        batches: iterable of model inputs (``[input_x, input_y]``).

    Returns:
        The number of batches averaged.

    Raises:
        ValueError: no BN layer, or no batch.
    """
    layers = batch_norm_layers(model)
    if not layers:
        raise ValueError(f"model {model.name!r} has no BatchNormalization layer to recompute")
    momenta = [layer.momentum for layer in layers]
    count = 0
    try:
        for count, inputs in enumerate(batches, start=1):
            for layer in layers:
                layer.momentum = 1.0 - 1.0 / count
            model(inputs, training=True)
    finally:
        for layer, momentum in zip(layers, momenta):
            layer.momentum = momentum
    if count == 0:
        raise ValueError("recompute_batch_norm: no batches given")
    return count


def precise_batch_norm(model: keras.Model, train_sources: list, n_batches: int, batch_size: int,
                       seed: int, first_step: int = 0) -> int:
    """:func:`recompute_batch_norm` over batches ``first_step`` onwards of the
    BN stream (:data:`sampling.BN_STREAM`), so the training stream is unchanged."""
    batches = PatchDataset(train_sources, batch_size, n_batches, seed, first_step, BN_STREAM)
    return recompute_batch_norm(model, (batches[i][0] for i in range(n_batches)))


class PreciseBatchNorm(keras.callbacks.Callback):
    """:func:`precise_batch_norm` at each epoch end, before validation, from
    BN-stream batch ``epoch * n_batches`` (the same after a resume)."""

    def __init__(self, train_sources: list, n_batches: int, batch_size: int, seed: int):
        super().__init__()
        self.train_sources, self.n_batches = train_sources, n_batches
        self.batch_size, self.seed = batch_size, seed

    def on_epoch_end(self, epoch, logs=None):
        if logs is not None and not finite(logs.get("loss")):
            return
        precise_batch_norm(self.model, self.train_sources, self.n_batches, self.batch_size,
                           self.seed, first_step=epoch * self.n_batches)


class HCIValidation(keras.callbacks.Callback):
    """:func:`validation_logs` on ``picks`` written into each epoch's logs,
    where later callbacks (CSVLogger, a user's) see them."""

    def __init__(self, picks, log=print):
        super().__init__()
        self.picks, self.log = picks, log

    def on_epoch_end(self, epoch, logs=None):
        if logs is None or not finite(logs.get("loss")):
            return
        logs.update(validation_logs(self.model, self.picks))
        line = (f"  validation: MAE {logs['val_mae']:.4f}  BadPix0.07 "
                f"{logs[MONITOR]:.2f}  MSE*100 {logs['val_mse_x100']:.3f}")
        if len(self.picks) > 1:
            line += "  (" + ", ".join(f"{s.name} {logs[val_key(MONITOR_METRIC, s.name)]:.2f}"
                                      for s, _, _ in self.picks) + ")"
        self.log(line)
