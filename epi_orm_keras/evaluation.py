"""A scene's full-resolution disparity map, its files and its scores
(:class:`SceneResult`); the figures are :mod:`figures`', the tables and
metrics.json :mod:`reports`'.

One patch pair per pixel and no post-processing, as the original's test, cut by
:func:`epi.cut_patch_pairs` in chunks, so memory stays bounded; border pixels
use edge padding, so the map is the full H x W (the original left the 14-pixel
border out).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import keras
import numpy as np

from . import epi, hci, map_files, metrics, symmetry, toolkit
from .figures import display_range, figure_png, scene_figure
from .formats import write_atomic
from .lightfield import LightField
from .inference import DEFAULT_BATCH, confidence as confidence_of, predict_maps
from .model import config_from_model

ARRAY_FIELDS = ("disparity", "confidence", "toolkit_scores")
""":class:`SceneResult` fields that stay in memory (figures), never in metrics.json."""


@dataclasses.dataclass
class SceneResult:
    """One scene's map from one weights file or published source, as
    metrics.json records it (:meth:`to_json`) and the tables read it.

    Attributes:
        scene: the scene's name.
        weights: the row's label (weights file or published source).
        runtime_s: seconds to predict (the benchmark's runtime), NaN if unknown.
        shape: the map's [H, W]; input_y_order: the patches' view order;
            tta: the symmetries' names (None: one prediction) - predicted maps.
        metrics: the paper's figures (:func:`metrics.compute_metrics`);
            masks: the same per region mask; toolkit: ``{id: value}`` and
            toolkit_names: ``{id: name}`` (:mod:`toolkit`); sparsification:
            the confidence curve (with tta) - scenes with GT.
        outside_range: values far outside the scene's range (:func:`outside_range`).
        unscored: why a scene with GT has no figures.
        published: the published source's path; study: a study's record.
        disparity, confidence, toolkit_scores: (H, W) arrays and
            [toolkit.Score] for the figures (:data:`ARRAY_FIELDS`).
    """

    scene: str
    weights: str | None = None
    runtime_s: float = float("nan")
    shape: list | None = None
    input_y_order: str | None = None
    tta: list | None = None
    metrics: dict | None = None
    masks: dict | None = None
    toolkit: dict | None = None
    toolkit_names: dict | None = None
    sparsification: dict | None = None
    outside_range: dict | None = None
    unscored: str | None = None
    published: str | None = None
    study: dict | None = None
    disparity: np.ndarray | None = dataclasses.field(default=None, repr=False)
    confidence: np.ndarray | None = dataclasses.field(default=None, repr=False)
    toolkit_scores: list | None = dataclasses.field(default=None, repr=False)

    def to_json(self) -> dict:
        """metrics.json's record: every field that is set, less the arrays
        (``tta`` always on a predicted map: null means one prediction)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name not in ARRAY_FIELDS and (getattr(self, f.name) is not None
                                                   or (f.name == "tta" and self.shape))}


def evaluate_light_field(model: keras.Model, lf: LightField, out_dir, batch_size: int = DEFAULT_BATCH,
                         progress: bool = True, symmetries=None, extra_runtime_s: float = 0.0,
                         title: str = "", formats=()) -> SceneResult:
    """Predict one light field and write ``disp_maps/<scene>.pfm``,
    ``runtimes/<scene>.txt``, ``figures/<scene>.png`` and, with symmetries,
    ``confidence/<scene>.pfm`` under ``out_dir``.

    Args:
        model: an EPI-ORM model (best through :func:`inference.inference_model`).
        lf: the light field.
        out_dir: output folder.
        batch_size: model batch.
        progress: a progress bar.
        symmetries: None, or test-time symmetries (:func:`inference.predict_maps`).
        extra_runtime_s: seconds spent on the scene before (test-time
            adaptation), counted in its runtime as the benchmark requires.
        title: the figure's title.
        formats: map files besides the PFM (:data:`map_files.MAP_FORMATS`).

    Returns:
        The :class:`SceneResult`, its arrays set (confidence with symmetries).
    """
    out_dir = Path(out_dir)
    patch = config_from_model(model).patch
    start = time.perf_counter()
    stacks = epi.stacks_from_light_field(lf, patch)
    disp, spread = predict_maps(model, stacks, batch_size=batch_size, progress=progress,
                                symmetries=symmetries)
    confidence = None if spread is None else confidence_of(spread)
    runtime = time.perf_counter() - start + extra_runtime_s
    kinds = ("pfm", *(f for f in formats if f != "pfm"))
    lo, hi = scene_range(lf, disp)
    map_files.write_map(out_dir, lf.name, disp, lo, hi, kinds)
    write_atomic(out_dir / "runtimes" / f"{lf.name}.txt", f"{runtime:.6f}\n".encode())
    if confidence is not None:
        map_files.write_map(out_dir, lf.name, confidence, 0.0, 1.0, kinds,
                            what="confidence in (0, 1]", base="confidence")
    names = None if symmetries is None else [symmetry.symmetry_name(s) for s in symmetries]
    result = SceneResult(lf.name, runtime_s=runtime, shape=list(disp.shape),
                         input_y_order=patch.input_y_order, tta=names,
                         outside_range=outside_range(disp, lf), disparity=disp,
                         confidence=confidence)
    if lf.gt_disp is not None and min(disp.shape) <= 2 * hci.EVAL_BORDER:
        result.unscored = (f"{disp.shape[0]}x{disp.shape[1]} leaves no pixel inside the "
                           f"benchmark's {hci.EVAL_BORDER}-pixel border")
    elif lf.gt_disp is not None:
        result = dataclasses.replace(result, **score_map(disp, lf))
        if confidence is not None:
            result.sparsification = metrics.sparsification(disp, lf.gt_disp, confidence)
    figure = scene_figure(lf, disp, result.metrics, confidence, title,
                          scored=result.metrics is not None)
    write_atomic(out_dir / "figures" / f"{lf.name}.png", figure_png(figure))
    return result


def scene_range(lf: LightField, disp: np.ndarray) -> tuple[float, float]:
    """The range a map's files are coloured over: the scene's parameters.cfg
    disp_min..disp_max, else :func:`display_range`."""
    if lf.params.disp_min is not None and lf.params.disp_max is not None:
        return float(lf.params.disp_min), float(lf.params.disp_max)
    return display_range(lf, disp)


RANGE_MARGIN = 0.5
"""Pixels of a map more than this (px) outside its scene's disp_min..disp_max are counted."""


def outside_range(disp: np.ndarray, lf: LightField) -> dict | None:
    """``{"pixels", "share_pct", "disp_min", "disp_max", "margin"}``: the map's
    values more than :data:`RANGE_MARGIN` outside the scene's parameters.cfg
    range (a scene without one: None)."""
    lo, hi = lf.params.disp_min, lf.params.disp_max
    if lo is None or hi is None:
        return None
    with np.errstate(invalid="ignore"):
        count = int(np.sum((disp < lo - RANGE_MARGIN) | (disp > hi + RANGE_MARGIN)))
    return {"pixels": count, "share_pct": 100.0 * count / disp.size, "disp_min": lo,
            "disp_max": hi, "margin": RANGE_MARGIN}


def score_map(disp: np.ndarray, lf: LightField) -> dict:
    """A map's figures against ``lf``'s GT: the :class:`SceneResult` fields
    ``metrics``, ``masks``, ``toolkit``, ``toolkit_names`` and ``toolkit_scores``."""
    scores = toolkit.scene_scores(disp, lf.gt_disp, lf.name, lf.params,
                                  toolkit.read_masks(lf.path) if lf.path else {})
    return {"metrics": metrics.compute_metrics(disp, lf.gt_disp),
            "masks": {name: metrics.compute_metrics(disp, lf.gt_disp, mask=mask)
                      for name, mask in sorted(lf.masks.items())},
            "toolkit": {score.id: score.value for score in scores},
            "toolkit_names": {score.id: score.name for score in scores},
            "toolkit_scores": scores}


