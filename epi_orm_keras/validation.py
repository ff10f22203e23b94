"""Validation during training (paper Sec. 4.1: BadPix and MSE on held-out
pixels after every epoch): the fixed validation pixels, the scores in the
epoch logs, and the BN statistics recomputed before them ("precise BN", a
deviation: README "Deliberate deviations").

Validation, the benchmarks and the ablation score with these functions;
predictions go through :func:`inference.predict_batches`, the one inference
path of the project.
"""

from __future__ import annotations

import keras
import numpy as np

from . import metrics
from .metrics import finite
from .inference import predict_batches
from .model import batch_norm_layers
from .sampling import BN_STREAM, PatchDataset


def validation_pixels(val_sources: list, n_pixels: int, border: int, seed: int):
    """Fixed validation pixels: per validation scene, ``n_pixels`` (or all)
    centres drawn once from the HCI evaluation region (border excluded), within
    the source's ``centre_rows`` (a held-out region) and where the label is finite.

    Returns:
        [(source, ys, xs)] with int arrays (pixels,), one entry per scene.
    """
    rng = np.random.default_rng(seed + 7919)
    picks = []
    for source in val_sources:
        height, width = source.stacks.shape
        low, high = source.centre_rows or (0, height)
        ys, xs = np.mgrid[max(border, low):min(height - border, high), border:width - border]
        ys, xs = ys.ravel(), xs.ravel()
        finite = np.isfinite(source.label[ys, xs])
        ys, xs = ys[finite], xs[finite]
        if n_pixels and n_pixels < ys.size:
            sel = rng.choice(ys.size, n_pixels, replace=False)
            ys, xs = ys[sel], xs[sel]
        picks.append((source, ys, xs))
    return picks


def source_errors(model: keras.Model, picks, batch_size: int = 1024) -> dict:
    """``{scene name: prediction minus label at its validation pixels, (pixels,)}``."""
    from .epi import cut_patch_pairs

    errors = {}
    for source, ys, xs in picks:
        parts = []
        for start in range(0, ys.size, 8 * batch_size):
            y, x = ys[start:start + 8 * batch_size], xs[start:start + 8 * batch_size]
            px, py = cut_patch_pairs(source.stacks, y, x)
            parts.append(predict_batches(model, px, py, batch_size) - source.label[y, x])
        errors[source.name] = np.concatenate(parts) if parts else np.zeros(0, np.float32)
    return errors


def validation_errors(model: keras.Model, picks, batch_size: int = 1024) -> np.ndarray:
    """Prediction minus label at the fixed validation pixels, all scenes
    concatenated, shape (pixels,)."""
    return np.concatenate(list(source_errors(model, picks, batch_size).values()))


def validation_logs(model: keras.Model, picks, batch_size: int = 1024) -> dict:
    """Epoch-log entries: ``val_<metric>`` over all validation pixels pooled
    and, with several validation scenes, ``val_<scene>_<metric>`` for each."""
    per_source = source_errors(model, picks, batch_size)
    logs = {f"val_{key}": float(value) for key, value in metrics.summarise_errors(
        np.concatenate(list(per_source.values()))).items() if key in metrics.METRIC_KEYS}
    if len(per_source) > 1:
        for name, errors in per_source.items():
            logs.update({f"val_{name}_{key}": float(value) for key, value in
                         metrics.summarise_errors(errors).items() if key in metrics.METRIC_KEYS})
    return logs


def monitor_choices(names) -> list:
    """The epoch-log keys that can pick ``best.keras`` (BadPix 0.07, pooled or per
    scene) for validation sources ``names``."""
    names = list(names)
    return ["val_badpix_0.07"] + ([f"val_{name}_badpix_0.07" for name in names]
                                  if len(names) > 1 else [])


def recompute_batch_norm(model: keras.Model, batches) -> int:
    """Replace every BN layer's moving mean and variance by the plain average of
    its batch statistics over ``batches``, the weights held fixed ("precise BN",
    Wu & Johnson, "Rethinking 'Batch' in BatchNorm", 2021, Sec. 3).

    Why (the one place this is written): the moving averages (momentum
    :data:`model.BN_MOMENTUM`, as the original) mix statistics of the last hundred or
    so steps' weights, and RMSprop moves the weights enough in that window that
    the inference-mode network differs from the one being trained; the
    validation figures with and without it are in benchmarks/RESULTS.md.

    The average is exact: the n-th batch runs in training mode with momentum
    ``1 - 1/n``, so the first batch replaces the old statistics and every batch
    ends with weight 1/N. The calls are eager, which reads the momentum on
    every call, on every backend; nothing but the moving statistics changes.

    Args:
        model: a Keras model with BatchNormalization layers.
        batches: iterable of model inputs, e.g. ``[input_x, input_y]`` pairs of
            shape (B, 9, 29, 3) each, drawn from the training data.

    Returns:
        The number of batches averaged.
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
    """Recompute the BN statistics over ``n_batches`` training batches of
    ``batch_size`` (:func:`recompute_batch_norm`): batches ``first_step``
    .. ``first_step + n_batches - 1`` of the BN stream (:data:`sampling.BN_STREAM`),
    apart from the training stream, which is the same with or without them.
    """
    batches = PatchDataset(train_sources, batch_size, n_batches, seed, first_step, BN_STREAM)
    return recompute_batch_norm(model, (batches[i][0] for i in range(n_batches)))


class PreciseBatchNorm(keras.callbacks.Callback):
    """At each epoch end, before validation: recompute the BN statistics over
    ``n_batches`` training batches (:func:`precise_batch_norm`), so that the
    validated and saved network is the one being trained (the rationale is at
    :func:`recompute_batch_norm`). Batch ``epoch * n_batches + i`` of the
    BN stream: the same statistics after a resume."""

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
    """At each epoch end: BadPix 0.07/0.03/0.01, MSE*100 and MAE on the fixed
    validation pixels (:func:`validation_pixels`), written into the epoch logs
    (:func:`validation_logs`: ``val_<metric>`` pooled, and per scene when there
    are several), so that later callbacks (CSVLogger, a user's) see them."""

    def __init__(self, picks, log=print):
        super().__init__()
        self.picks, self.log = picks, log

    def on_epoch_end(self, epoch, logs=None):
        if logs is None or not finite(logs.get("loss")):
            return
        logs.update(validation_logs(self.model, self.picks))
        line = (f"  validation: MAE {logs['val_mae']:.4f}  BadPix0.07 "
                f"{logs['val_badpix_0.07']:.2f}  MSE*100 {logs['val_mse_x100']:.3f}")
        if len(self.picks) > 1:
            line += "  (" + ", ".join(f"{s.name} {logs[f'val_{s.name}_badpix_0.07']:.2f}"
                                      for s, _, _ in self.picks) + ")"
        self.log(line)
