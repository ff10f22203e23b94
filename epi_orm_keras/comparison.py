"""The weights files and published maps of one evaluation
(``epi-orm-evaluate``), each scene predicted and scored with every one of
them: the rows of one table, their files and the figures comparing them.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from . import evaluation, figures, formats, geometry, inference, memory, plan, presets, \
    reports, weights


def _order_source(args, report) -> str:
    if args.input_y_order:
        return "set by --input-y-order"
    if report is not None:
        return "default for an original Keras-2 file: the authors' test-script layout"
    return "recorded with the weights: the layout they were trained on"


@dataclasses.dataclass(frozen=True)
class WeightsEntry:
    """One ``--weights`` file of an evaluation: its label, the model to
    predict with (folded), the trained model, its output folder and its
    description (metrics.json's ``weights`` record)."""

    label: str
    model: object
    trained: object
    out: Path
    description: dict


def load_entries(args, labels, paths, out, precision, reason) -> list:
    """A :class:`WeightsEntry` per weights file.

    Raises:
        WeightsError: a file that cannot be loaded.
    """
    entries = []
    for label, path in zip(labels, paths):
        found = []
        trained = weights.load_model_file(path, input_y_order=args.input_y_order,
                                          report=found.append)
        memory.check_batch_memory(args.batch_size, trained.model_config.filters, False,
                                   "--batch-size")
        model = inference.inference_model(trained, fold=not args.keep_batch_norm,
                                          dtype=plan.dtype_policy_name(precision))
        report = found[0] if found else None
        cfg = trained.model_config
        if report is not None:
            print(report.summary())
        source, where = _order_source(args, report), presets.describe(path)
        print(f"{label}: {where}; input_y view order {cfg.input_y_order} ({source})")
        target = out / label if len(paths) > 1 else out
        entries.append(WeightsEntry(label, model, trained, target, {
            "label": label, "path": str(path), "source": where,
            "out": str(target), "input_y_order": cfg.input_y_order,
            "input_y_order_source": source, "format": "keras2" if report is not None else "keras3",
            "precision": precision, "precision_reason": reason}))
    return entries


def evaluate_scene(args, lf, entries, sources, results, out, symmetries, scene_model) -> None:
    """Predict and score ``lf`` with every entry and score each published
    map of it, appending to ``results``; the figures comparing them."""
    policy = plan.dtype_policy_name(entries[0].description["precision"])
    compared = []
    for entry in entries:
        model, changed = entry.model, None
        if scene_model is not None:
            student, changed = scene_model(entry.trained, lf, args.batch_size, policy)
            if student is not None:
                model = inference.inference_model(student, fold=not args.keep_batch_norm)
        result = evaluation.evaluate_light_field(
            model, lf, entry.out, args.batch_size, progress=not args.no_progress,
            symmetries=symmetries, extra_runtime_s=changed["seconds"] if changed else 0.0,
            title=entry.label, formats=args.formats)
        # A study's figures are rows of their own, never the paper comparison.
        result.weights = entry.label + (changed["label"] if changed else "")
        result.study = changed
        results.append(result)
        say_outside(result)
        export(args, lf, result.disparity, entry.out)
        compared.append(result)
        if len(entries) > 1:
            own = [r for r in results if r.weights == result.weights]
            reports.write_metrics(own, entry.out / "metrics.json", weights=[entry.description])
    for source in sources:
        disp = source.read(lf.name, lf.shape)
        result = evaluation.SceneResult(lf.name, source.label, published=str(source.path),
                                        runtime_s=source.runtime(lf.name) or float("nan"),
                                        disparity=disp)
        if disp is None:
            result.unscored = f"{source.label} has no map of {lf.name}"
            print(f"  {source.label}: no map of {lf.name}")
        else:
            if lf.gt_disp is not None:
                result = dataclasses.replace(result, **evaluation.score_map(disp, lf))
            compared.append(result)
        results.append(result)
    if len(compared) > 1:
        figures.comparison_figure(lf, [(r.weights, r.disparity, r.metrics) for r in compared],
                                  out / "figures" / f"compare_{lf.name}.png")
    scored = [r for r in compared if r.toolkit_scores]
    if scored:
        figures.toolkit_overview(lf, [(r.weights, r.disparity, r.toolkit_scores) for r in scored],
                                 out / "figures" / f"overview_{lf.name}.png")
        figures.badpix_curve(lf, [(r.weights, r.disparity) for r in scored],
                             out / "figures" / f"badpix_curve_{lf.name}.png")
    for r in results[-len(entries) - len(sources):]:
        # Full-size arrays: only this scene's figures need them.
        r.disparity = r.confidence = r.toolkit_scores = None


def say_outside(result) -> None:
    """One line when a map leaves its scene's disparity range (never silently)."""
    outside = result.outside_range
    if outside and outside["pixels"]:
        print(f"  {result.weights}: {outside['pixels']:,} pixels ({outside['share_pct']:.2f} %)"
              f" more than {outside['margin']:g} px outside the scene's range "
              f"{outside['disp_min']:g}..{outside['disp_max']:g} (parameters.cfg)")


def export(args, lf, disparity, folder) -> None:
    """``--export``: the map as depth (metres) and as a coloured point cloud."""
    if "depth" in args.export:
        formats.write_pfm(folder / "depth" / f"{lf.name}.pfm",
                          geometry.disparity_to_depth(disparity, lf.params).astype(np.float32))
    if "pointcloud" in args.export:
        geometry.write_ply(folder / "pointclouds" / f"{lf.name}.ply",
                           geometry.point_cloud(disparity, lf.params, lf.centre))
