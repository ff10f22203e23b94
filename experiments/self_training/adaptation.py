"""Test-time adaptation (``python -m experiments.self_training.adapt``):
self-training on the light field being predicted, from its own views only.

Not part of the paper's method, and never its comparison: the teacher (the
weights being evaluated) labels every ``stride``-th pixel of the scene with
the median of its 8 symmetric predictions where their spread is at most
``threshold`` (:mod:`.pseudo_labels`); a copy of the network is
fine-tuned on those labels for ``steps`` steps (RMSprop, MAE, BN frozen in
inference mode, so its statistics stay the trained ones: recomputing them on
one scene loses the absolute disparity level, NOTES.md); the copy then
predicts the scene. The time it takes is part of the scene's runtime. No GT
is read; it works on a user's own capture as on a benchmark scene.
"""

from __future__ import annotations

import time

import keras
import numpy as np

from epi_orm_keras import epi
from epi_orm_keras.cache import CachedScene, labelled_centres
from epi_orm_keras.sources import SourceKind
from epi_orm_keras.inference import inference_model
from epi_orm_keras.model import config_from_model
from epi_orm_keras.sampling import PatchDataset
from epi_orm_keras.optimizer import compile_model

from .pseudo_gt import coverage, pseudo_gt
from .config import AdaptSettings
from .pseudo_labels import teacher_maps

def adapt(model: keras.Model, lf, settings: AdaptSettings, batch_size: int = 512,
          log=print, dtype: str | None = None, progress: bool = False):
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
        progress: a progress bar over the fine-tuning steps.

    Returns:
        (student, record): the adapted copy (None when no pixel was
        confident enough: nothing to adapt on), and ``{"steps"`` (the steps
        really run), ``"requested_steps", "threshold", "stride", "lr",
        "coverage", "labelled_pixels", "seconds", "label"}``.
    """
    start = time.perf_counter()
    patch = config_from_model(model).patch
    stacks = epi.stacks_from_light_field(lf, patch)
    median, spread = teacher_maps(inference_model(model, dtype=dtype), stacks, settings.stride,
                                  batch_size, progress=False)
    label = pseudo_gt(median, spread, settings.threshold)
    record = {"steps": 0, "requested_steps": settings.steps, "threshold": settings.threshold, "stride": settings.stride,
              "lr": settings.lr, "coverage": coverage(label, settings.stride),
              "labelled_pixels": int(np.isfinite(label).sum())}
    # BN frozen: inference mode, the trained statistics (model.BN_MODES).
    student = type(model).from_config({**model.get_config(), "dtype": dtype or model.policy,
                                       "batch_norm": "frozen"})
    student.set_weights(model.get_weights())
    if not record["labelled_pixels"]:
        record.update(seconds=time.perf_counter() - start, label=" (not adapted)")
        log(f"--adapt: {lf.name}: no pixel's 8 symmetric predictions agree within "
            f"{settings.threshold:g} px: nothing to adapt on; predicted with the weights as "
            "they are (0 steps)")
        return None, record
    if settings.steps:
        scene = CachedScene.from_stacks(lf.name, stacks, label, SourceKind.PARTIAL,
                                        labelled_centres(label, patch.margin))
        compile_model(student, settings.lr)
        batches = PatchDataset([scene], settings.batch_size, settings.steps, settings.seed)
        student.fit(batches, epochs=1, shuffle=False, verbose="auto" if progress else 0)
        record["steps"] = settings.steps
    record.update(seconds=time.perf_counter() - start, label=f" +adapt {record['steps']}")
    log(f"--adapt: {lf.name}: {record['labelled_pixels']} pseudo-labelled pixels "
        f"({100 * record['coverage']:.1f}% of the stride-{settings.stride} grid), "
        f"{record['steps']} steps, {record['seconds']:.0f} s")
    return student, record
