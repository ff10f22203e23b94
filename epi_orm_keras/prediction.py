"""The Python prediction call: one light field in, its disparity (and confidence) out."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import keras
import numpy as np

from . import epi, runtime, symmetry
from .inference import DEFAULT_BATCH, inference_model, predict_maps
from .lightfield import LightField, read_light_field
from .model import EPIORM


@dataclasses.dataclass(frozen=True)
class Prediction:
    """What :func:`predict` returns.

    Attributes:
        disparity: float32 (H, W), pixels of the centre view (HCI sign convention).
        confidence: float32 (H, W) in (0, 1] with ``tta``
            (:func:`inference.tta_confidence`), else None.
        seconds: the prediction's wall time (patches and network).
        precision: "fp32" or "bf16", as computed.
        precision_reason: why that precision.
    """

    disparity: np.ndarray
    confidence: np.ndarray | None
    seconds: float
    precision: str
    precision_reason: str


def predict(model: keras.Model, light_field, tta: bool = False, precision: str = "auto",
            batch_size: int = DEFAULT_BATCH, progress: bool = False) -> Prediction:
    """Predict the disparity map of one light field.

    Args:
        model: an :class:`~epi_orm_keras.model.EPIORM`, e.g. from
            :func:`epi_orm_keras.load`; it carries its ``input_y`` view order.
        light_field: a :class:`~epi_orm_keras.lightfield.LightField`, or the
            path of an HCI scene folder or a capture folder (``NNNN_RR_CC.png``).
        tta: the median of the 8 symmetric copies (8x the time) and a confidence map.
        precision: "auto" (bf16 where the machine computes it natively,
            :func:`runtime.resolve_precision`), "fp32" or "bf16".
        batch_size: model batch.
        progress: show a progress bar.

    Returns:
        A :class:`Prediction`.

    Raises:
        LightFieldError: the folder is missing or malformed.
        RuntimeSettingError: an unknown precision.
        TypeError: ``model`` is not an EPI-ORM model.
    """
    if not isinstance(model, EPIORM):
        raise TypeError(f"model must be an EPI-ORM model (epi_orm_keras.load), got a "
                        f"{type(model).__name__}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    chosen, reason = runtime.resolve_precision(precision)
    lf = light_field if isinstance(light_field, LightField) else read_light_field(
        Path(light_field), load_gt=False)
    fast = inference_model(model, dtype=runtime.dtype_policy_name(chosen))
    start = time.perf_counter()
    stacks = epi.stacks_from_light_field(lf, model.model_config.patch)
    disparity, confidence = predict_maps(fast, stacks, batch_size=batch_size, progress=progress,
                                         symmetries=symmetry.SYMMETRIES if tta else None)
    return Prediction(disparity, confidence, time.perf_counter() - start, chosen, reason)
