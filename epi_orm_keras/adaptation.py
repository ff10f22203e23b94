"""Test-time adaptation (opt-in, ``evaluate.py --adapt STEPS``): self-training
on the light field being predicted, from its own views only.

Not part of the paper's method, and never its comparison: the teacher (the
weights being evaluated) labels every ``stride``-th pixel of the scene with
the median of its 8 symmetric predictions where their spread is at most
``threshold`` (:mod:`epi_orm_keras.pseudo_labels`); a copy of the network is
fine-tuned on those labels for ``steps`` steps (RMSprop, MAE, BN frozen in
inference mode, so its statistics stay the trained ones: recomputing them on
one scene loses the absolute disparity level, RESULTS.md); the copy then
predicts the scene. The time it takes is part of the scene's runtime. No GT
is read; it works on a user's own capture as on a benchmark scene.
"""

from __future__ import annotations

import dataclasses
import time

import keras
import numpy as np

from . import epi
from .cache import CachedSource, labelled_centres
from .config import PseudoLabelConfig
from .inference import inference_model
from .model import config_from_model
from .pseudo_gt import coverage, pseudo_gt
from .pseudo_labels import teacher_maps
from .sampling import PatchDataset
from .training import compile_model


@dataclasses.dataclass(frozen=True)
class AdaptSettings:
    """Test-time adaptation settings.

    Attributes:
        steps: fine-tuning steps (0: none).
        threshold: pseudo-label spread threshold (px), as for training.
        stride: label every ``stride``-th pixel.
        lr: RMSprop learning rate.
        batch_size: fine-tuning batch.
        seed: seed of the batch stream.
    """

    steps: int = 0
    threshold: float = PseudoLabelConfig.threshold
    stride: int = 3
    lr: float = 1e-5
    batch_size: int = 64
    seed: int = 0


def adapt(model: keras.Model, lf, settings: AdaptSettings, batch_size: int = 512,
          log=print, dtype: str | None = None) -> tuple[keras.Model, dict]:
    """Fine-tune a copy of ``model`` on ``lf``'s own confident pseudo labels.

    Args:
        model: the trained network (an :class:`~epi_orm_keras.model.EPIORM`,
            BN not folded; it is left unchanged).
        lf: the light field to predict (its GT, if any, is not read).
        settings: :class:`AdaptSettings`.
        batch_size: model batch of the teacher's predictions.
        log: progress lines.
        dtype: the dtype policy of the teacher's predictions and of the
            student (e.g. "mixed_bfloat16"); None: ``model``'s.

    Returns:
        (student, record): the adapted copy, and ``{"steps", "threshold",
        "stride", "lr", "coverage", "labelled_pixels", "seconds"}``.
    """
    start = time.perf_counter()
    patch = config_from_model(model).patch
    stacks = epi.stacks_from_light_field(lf, patch)
    median, spread = teacher_maps(inference_model(model, dtype=dtype), stacks, settings.stride,
                                  batch_size, progress=False)
    label = pseudo_gt(median, spread, settings.threshold)
    record = {"steps": settings.steps, "threshold": settings.threshold, "stride": settings.stride,
              "lr": settings.lr, "coverage": coverage(label, settings.stride),
              "labelled_pixels": int(np.isfinite(label).sum())}
    # BN frozen: inference mode, the trained statistics (model.BN_MODES).
    student = type(model).from_config({**model.get_config(), "dtype": dtype or model.policy,
                                       "batch_norm": "frozen"})
    student.set_weights(model.get_weights())
    if record["labelled_pixels"] and settings.steps:
        source = CachedSource(lf.name, 0.0, stacks, label, None,
                              labelled_centres(label, patch.margin))
        compile_model(student, settings.lr)
        batches = PatchDataset([[source]], settings.batch_size, settings.steps, settings.seed)
        student.fit(batches, epochs=1, shuffle=False, verbose=0)
    record["seconds"] = time.perf_counter() - start
    log(f"--adapt: {lf.name}: {record['labelled_pixels']} pseudo-labelled pixels "
        f"({100 * record['coverage']:.1f}% of the stride-{settings.stride} grid), "
        f"{settings.steps} steps, {record['seconds']:.0f} s")
    return student, record
