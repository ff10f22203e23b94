"""The evaluation's reports: metrics.json (strict JSON) and the tables of
the paper's metrics and of the evaluation toolkit's, from
:class:`evaluation.SceneResult` s."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import hci, metrics
from .formats import write_atomic


def _means_by_weights(results: list) -> dict:
    """``{weights label (None if unlabelled): (scored scenes, {key: mean})}`` over
    the :class:`SceneResult` s that have metrics, labels in order of appearance."""
    means = {}
    for label in dict.fromkeys(r.weights for r in results):
        scored = [r.metrics for r in results if r.metrics and r.weights == label]
        if scored:
            means[label] = (len(scored), {key: float(np.mean([m[key] for m in scored]))
                                          for key in metrics.HCI_KEYS})
    return means


def write_metrics(results: list, path, weights: list | None = None) -> None:
    """Write strict JSON (NaN as null) of :class:`SceneResult` s (``scenes``),
    their ``mean`` over scored scenes per weights label, and the ``weights``
    descriptions, atomically."""
    summary = {}
    if weights is not None:
        summary["weights"] = weights
    summary["scenes"] = [r.to_json() for r in results]
    labels = list(dict.fromkeys(r.weights for r in results))
    means = {label: values for label, (_, values) in _means_by_weights(results).items()}
    if means:
        summary["mean"] = means[labels[0]] if len(labels) == 1 else means
    write_atomic(Path(path), json.dumps(_strict(summary), indent=2, allow_nan=False).encode())


def _strict(value):
    """``value`` with NaN/inf floats (a metric of an empty mask) as None: strict JSON."""
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def format_table(results: list) -> str:
    """Per-scene BadPix 0.07/0.03/0.01 and MSE*100, one row per scene and
    weights file (``"weights"`` label), the paper's row after each scene, and
    the mean per weights file over scored scenes."""
    labels = list(dict.fromkeys(r.weights or "-" for r in results))
    wide = max([len("weights")] + [len(label) for label in labels])
    header = (f"{'scene':<14}{'weights':<{wide + 2}}{'input_y':<14}{'BP0.07':>9}{'BP0.03':>9}"
              f"{'BP0.01':>9}{'MSE*100':>9}{'time s':>9}")
    lines = [header, "-" * len(header)]
    scenes = list(dict.fromkeys(r.scene for r in results))
    for scene in scenes:
        for r in (r for r in results if r.scene == scene):
            if r.metrics:
                figures = "".join(f"{r.metrics[k]:>9.3f}" for k in metrics.HCI_KEYS)
            else:
                figures = f"{'too small' if r.unscored else 'no GT':>9}{'':>27}"
            lines.append(f"{scene:<14}{r.weights or '-':<{wide + 2}}"
                         f"{r.input_y_order or '-':<14}{figures}{r.runtime_s:>9.1f}")
            if r.sparsification:
                lines.extend(_sparsification_lines(r.sparsification))
        paper = hci.PAPER_RESULTS.get(scene, {}).get("EPI-ORM")
        if paper:
            lines.append(f"{scene:<14}{'paper EPI-ORM':<{wide + 2}}{'':<14}{paper[0]:>9.3f}"
                         f"{'-':>9}{'-':>9}{paper[1]:>9.3f}")
    for label, (count, means) in _means_by_weights(results).items():
        if count > 1:
            lines.append(f"{'mean':<14}{label or '-':<{wide + 2}}{'':<14}"
                         + "".join(f"{means[k]:>9.3f}" for k in metrics.HCI_KEYS))
    return "\n".join(lines)


def toolkit_table(results: list) -> str:
    """Per scene with GT, every toolkit metric (a row each, under its
    toolkit name and id) for every method (a column each); "" when none."""
    blocks = []
    for scene in dict.fromkeys(r.scene for r in results):
        rows = [r for r in results if r.scene == scene and r.toolkit]
        if not rows:
            continue
        names = {}
        for r in rows:
            names.update(r.toolkit_names)
        labels = [r.weights or "-" for r in rows]
        wide = max(len(n) + len(i) + 3 for i, n in names.items())
        col = max(12, *(len(label) + 2 for label in labels))
        lines = [f"{scene}: the evaluation toolkit's metrics",
                 f"{'metric (id)':<{wide}}" + "".join(f"{label:>{col}}" for label in labels)]
        for key, name in names.items():
            cells = "".join(f"{r.toolkit.get(key, float('nan')):>{col}.3f}" for r in rows)
            lines.append(f"{f'{name} ({key})':<{wide}}{cells}")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _sparsification_lines(curve: dict) -> list[str]:
    """The table's lines for a sparsification curve (:func:`metrics.sparsification`)."""
    shares = " / ".join(f"{round(100 * f)}" for f in curve["fractions"])
    lines = [f"  most confident {shares} % of pixels:"]
    for key, name in (("badpix_0.07", "BadPix 0.07"), ("mse_x100", "MSE*100")):
        values = " / ".join(f"{v:.2f}" if key.startswith("badpix") else f"{v:.3f}"
                            for v in curve[key])
        lines.append(f"    {name:<12}{values}   (AUSE {curve[f'ause_{key}']:.3f})")
    return lines
