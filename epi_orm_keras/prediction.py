"""The Python prediction call: one light field in, its disparity (and confidence) out."""

from __future__ import annotations

import dataclasses
import time
import weakref
import zlib
from pathlib import Path

import keras
import numpy as np

from . import epi, map_files, memory, plan, symmetry
from .inference import DEFAULT_BATCH, confidence, inference_model, predict_maps
from .config import MAX_BATCH
from .lightfield import LightField, check_views, read_light_field
from .model import EPIORM


@dataclasses.dataclass(frozen=True)
class Prediction:
    """:func:`predict`'s result: the centre view's float32 (H, W) ``disparity``
    (px, HCI sign), its ``confidence`` in (0, 1] under ``tta`` (else None),
    the wall ``seconds``, and the ``precision`` computed in and why."""

    disparity: np.ndarray
    confidence: np.ndarray | None
    seconds: float
    precision: str
    precision_reason: str
    disparity_range: tuple | None = None
    """The scene's parameters.cfg (disp_min, disp_max), when it has one."""
    name: str = "disparity"
    """The light field's name: the saved files' stem."""

    def save(self, folder, formats=("pfm", "png", "npy")) -> list[Path]:
        """Write the disparity (and the confidence) in each of ``formats``
        (:data:`map_files.MAP_FORMATS`) under ``folder``; returns the files.

        Raises:
            ValueError: an unknown format.
            OSError: a file cannot be written (nothing half-written is left).
        """
        finite = self.disparity[np.isfinite(self.disparity)]
        lo, hi = self.disparity_range or ((float(np.percentile(finite, 1)),
                                          float(np.percentile(finite, 99)))
                                         if finite.size else (-1.0, 1.0))
        written = map_files.write_map(folder, self.name, self.disparity, lo, hi, formats)
        if self.confidence is not None:
            written += map_files.write_map(folder, self.name, self.confidence, 0.0, 1.0,
                                           formats, what="confidence in (0, 1]",
                                           base="confidence")
        return written


_FOLDED = weakref.WeakKeyDictionary()
"""Per model: ``{dtype policy: (weights checksum, folded model)}``."""


def _folded(model: EPIORM, dtype: str) -> keras.Model:
    """``inference_model(model, dtype=dtype)``, folded once per model and dtype
    and folded again only when the model's weights have changed since."""
    checksum = 0
    for array in model.get_weights():
        checksum = zlib.crc32(np.ascontiguousarray(array).view(np.uint8), checksum)
    kept = _FOLDED.setdefault(model, {})
    if dtype not in kept or kept[dtype][0] != checksum:
        kept[dtype] = (checksum, inference_model(model, dtype=dtype))
    return kept[dtype][1]


def predict(model: keras.Model, light_field, tta: bool = False, precision: str = "auto",
            batch_size: int = DEFAULT_BATCH, progress: bool = True) -> Prediction:
    """Predict the disparity map of one light field.

    Args:
        model: an :class:`~epi_orm_keras.model.EPIORM` (:func:`epi_orm_keras.load`).
        light_field: a :class:`~epi_orm_keras.lightfield.LightField`, or an
            HCI scene or capture folder.
        tta: the median of the 8 symmetric copies (8x the time) and a confidence.
        precision: "auto" (:func:`plan.resolve_precision`), "fp32" or "bf16".
        batch_size: model batch.
        progress: say the pixels first, then a bar on a terminal or a line at
            least every minute when redirected.

    Raises:
        LightFieldError: the folder is missing or malformed; views that are
            not :data:`lightfield.VIEW_CONVENTION` (NaN, float in [0, 1], uint16).
        RuntimeSettingError: an unknown precision; a batch that does not fit in memory.
        ValueError: a batch outside 1..:data:`config.MAX_BATCH`.
        TypeError: ``model`` is not an EPI-ORM model.
    """
    if not isinstance(model, EPIORM):
        raise TypeError(f"model must be an EPI-ORM model (epi_orm_keras.load), got a "
                        f"{type(model).__name__}")
    if (isinstance(batch_size, bool) or not isinstance(batch_size, int)
            or not 1 <= batch_size <= MAX_BATCH):
        raise ValueError(f"batch_size must be an integer from 1 to {MAX_BATCH:,}, got "
                         f"{batch_size!r}")
    memory.check_batch_memory(batch_size, model.model_config.filters, False, "batch_size")
    chosen, reason = plan.resolve_precision(precision)
    lf = light_field if isinstance(light_field, LightField) else read_light_field(
        Path(light_field), load_gt=False)
    check_views(lf)
    if progress:
        height, width = lf.shape
        copies = f" x {len(symmetry.SYMMETRIES)} symmetric copies (8x the time)" if tta else ""
        print(f"predict {lf.name}: {height}x{width} = {height * width:,} pixels{copies}, "
              f"{chosen}", flush=True)
    fast = _folded(model, plan.dtype_policy_name(chosen))
    start = time.perf_counter()
    stacks = epi.stacks_from_light_field(lf, model.model_config.patch)
    disparity, spread = predict_maps(fast, stacks, batch_size=batch_size, progress=progress,
                                     symmetries=symmetry.SYMMETRIES if tta else None)
    span = ((lf.params.disp_min, lf.params.disp_max)
            if None not in (lf.params.disp_min, lf.params.disp_max) else None)
    return Prediction(disparity, None if spread is None else confidence(spread),
                      time.perf_counter() - start, chosen, reason, span, lf.name)
