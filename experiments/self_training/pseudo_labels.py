"""Pseudo ground truth for light fields without GT: self-training labels from
a teacher's test-time symmetries (the self-training study, NOTES.md).

A deviation from the paper (which trains on the 16 scenes with GT only): the
teacher predicts every ``stride``-th pixel from the 8 disparity-preserving
symmetric copies of its patch pair (:data:`symmetry.SYMMETRIES`, as
``evaluate.py --tta``); the median of the 8 is the label where their spread
(max - min) is at most ``threshold`` pixels, NaN elsewhere.

Each scene becomes a scene folder of its own in the HCI layout
(:mod:`.pseudo_gt`), which the core trains on through its one seam for such
data, ``train.py --extra-scenes OUT/*`` (a GT with NaN where unlabelled).
Every source is read and checked before the first is labelled. Scenes
already labelled by the same teacher, symmetries and stride are not predicted
again (an interrupted run resumes; a new ``--threshold`` only re-thresholds).

    python -m experiments.self_training.pseudo_labels --out runs/pseudo --stride 2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from epi_orm_keras import formats, lightfield
from epi_orm_keras.cli import error_exit
from epi_orm_keras.formats import LightFieldError
from epi_orm_keras.hci import GT_FILE

from .config import PseudoLabelConfig
from .pseudo_gt import (MEDIAN_FILE, RECORD_FILE, SPREAD_FILE, PseudoLabelError, check_source,
                        coverage, file_sha256, grid_pixels, link_views, pseudo_gt)


def teacher_maps(model, stacks, stride: int = 1, batch_size: int = 512, symmetries=None,
                 progress: bool = True):
    """Median and spread of the teacher's predictions for the symmetric copies.

    Args:
        model: the teacher (pass it through :func:`inference.inference_model`).
        stacks: :class:`epi.EPIStacks` of the light field, in the teacher's order.
        stride: every ``stride``-th pixel (:func:`grid_pixels`); others stay NaN.
        batch_size: model batch.
        symmetries: default all 8 of :data:`symmetry.SYMMETRIES`.
        progress: a Keras progress bar.

    Returns:
        (median, spread): float32 (H, W) each.
    """
    import keras

    from epi_orm_keras.epi import cut_patch_pairs
    from epi_orm_keras.inference import symmetric_predictions
    from epi_orm_keras.symmetry import SYMMETRIES

    symmetries = SYMMETRIES if symmetries is None else symmetries
    median = np.full(stacks.shape, np.nan, np.float32)
    spread = np.full(stacks.shape, np.nan, np.float32)
    ys, xs = grid_pixels(stacks.shape, stride)
    bar = keras.utils.Progbar(ys.size) if progress else None
    chunk = 4 * batch_size
    for start in range(0, ys.size, chunk):
        y, x = ys[start:start + chunk], xs[start:start + chunk]
        px, py = cut_patch_pairs(stacks, y, x)
        preds = symmetric_predictions(model, px, py, batch_size, symmetries)
        median[y, x] = np.median(preds, axis=0)
        spread[y, x] = preds.max(axis=0) - preds.min(axis=0)
        if bar is not None:
            bar.add(y.size)
    return median, spread


def _sources(cfg: PseudoLabelConfig) -> list:
    """(name, folder, light field) of every requested scene, each read and
    checked before any prediction.

    Raises:
        PseudoLabelError: nothing to label, a held-out scene, a missing or
            empty folder, or a name given twice.
        LightFieldError: a folder whose views cannot be read (named).
    """
    sources = []
    if cfg.scenes:
        data_dir = lightfield.resolve_data_dir(cfg.data_dir)
        if data_dir is None:
            raise PseudoLabelError("--scenes needs a dataset folder: pass --data-dir or set "
                                   f"${lightfield.DATA_ENV}")
        for name in cfg.scenes:
            check_source(name)
            sources.append((name, lightfield.find_scene(name, data_dir)))
    for folder in map(Path, cfg.lf_dirs):
        if not folder.is_dir():
            raise PseudoLabelError(f"--lf-dirs {folder}: light-field folder not found")
        sources.append((folder.name, folder))
    if not sources:
        raise PseudoLabelError("nothing to label: give --scenes or --lf-dirs")
    names = [name for name, _ in sources]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise PseudoLabelError(f"scene names given twice: {twice} (each gets the folder "
                               f"{cfg.out}/<name>); rename one of the folders")
    checked = []
    for name, folder in sources:
        check_source(name, folder)
        checked.append((name, folder, lightfield.read_light_field(folder, load_gt=False)))
    return checked


def label_scenes(cfg: PseudoLabelConfig, log=print) -> list:
    """Pseudo-label every scene of ``cfg`` (see the module docstring).

    Returns:
        The records written, one per scene.

    Raises:
        PseudoLabelError, LightFieldError, WeightsError, OSError: bad input,
            before any prediction; PseudoLabelError after a scene's maps when
            no pixel of it is labelled at ``cfg.threshold`` (its maps are kept
            for a re-threshold, no GT is written).
    """
    from epi_orm_keras import epi, inference, runtime, symmetry
    from epi_orm_keras.presets import weights_file
    from epi_orm_keras.weights import load_model_file

    sources = _sources(cfg)
    out = Path(cfg.out)
    formats.check_output_dir(out, "--out")
    teacher_sha = file_sha256(weights_file(cfg.weights))
    model = load_model_file(cfg.weights)
    model_cfg = model.model_config
    fast = inference.inference_model(model, dtype=runtime.dtype_policy_name(cfg.precision))
    symmetries = [list(s) for s in symmetry.SYMMETRIES]
    records = []
    for name, folder, lf in sources:
        scene_dir = out / name
        previous = _previous_maps(scene_dir, teacher_sha, symmetries, cfg.stride, folder)
        if previous is None:
            log(f"pseudo-labels: {name}: teacher with {len(symmetries)} symmetries, stride "
                f"{cfg.stride}")
            stacks = epi.stacks_from_light_field(lf, model_cfg.patch)
            median, spread = teacher_maps(fast, stacks, cfg.stride, cfg.batch_size, symmetries)
            formats.write_pfm(scene_dir / MEDIAN_FILE, median)
            formats.write_pfm(scene_dir / SPREAD_FILE, spread)
        else:
            log(f"pseudo-labels: {name}: teacher maps of an earlier run reused")
            median, spread = previous
        label = pseudo_gt(median, spread, cfg.threshold)
        labelled = int(np.isfinite(label).sum())
        if labelled == 0:
            (scene_dir / GT_FILE).unlink(missing_ok=True)
            raise PseudoLabelError(f"{scene_dir}: no pixel of {name} has a spread within "
                                   f"--threshold {cfg.threshold:g} px, so it would train "
                                   "nothing; a larger threshold re-uses its maps")
        link_views(folder, scene_dir)
        formats.write_pfm(scene_dir / GT_FILE, label)
        record = {"scene": name, "source": str(Path(folder).resolve()),
                  "teacher": str(cfg.weights), "teacher_sha256": teacher_sha,
                  "teacher_input_y_order": model_cfg.input_y_order,
                  "symmetries": symmetries, "stride": cfg.stride, "threshold": cfg.threshold,
                  "precision": cfg.precision, "coverage": coverage(label, cfg.stride),
                  "labelled_pixels": labelled}
        formats.write_atomic(scene_dir / RECORD_FILE, json.dumps(record, indent=2).encode())
        log(f"pseudo-labels: {name}: {labelled} pixels labelled "
            f"({100 * record['coverage']:.1f}% of the grid) -> {scene_dir}")
        records.append(record)
    return records


def _previous_maps(scene_dir: Path, teacher_sha: str, symmetries, stride: int, source):
    """(median, spread) of an earlier run with the same teacher, symmetries,
    stride and source, else None."""
    try:
        record = json.loads((scene_dir / RECORD_FILE).read_text())
        same = (record["teacher_sha256"] == teacher_sha and record["symmetries"] == symmetries
                and record["stride"] == stride
                and Path(record["source"]) == Path(source).resolve())
        if not same:
            return None
        return (formats.read_pfm(scene_dir / MEDIAN_FILE),
                formats.read_pfm(scene_dir / SPREAD_FILE))
    except (OSError, ValueError, KeyError, TypeError, LightFieldError):
        return None


def main(argv=None) -> int:
    from epi_orm_keras import cli, runtime

    parser = argparse.ArgumentParser(prog="python -m experiments.self_training.pseudo_labels",
                                     description=__doc__.split("\n\n")[0])
    cli.add_config_arguments(parser, PseudoLabelConfig, "pseudo-labelling")
    parser.add_argument("--backend", choices=runtime.BACKENDS, default=None)
    args = parser.parse_args(argv)
    cli.check_config_arguments(parser, args, PseudoLabelConfig)
    given = cli.given_values(args, PseudoLabelConfig)
    if given.get("lf_dirs") and "scenes" not in given:
        given["scenes"] = ()          # --lf-dirs alone labels those folders only
    cfg = PseudoLabelConfig(**given)
    from epi_orm_keras.presets import weights_file

    if not weights_file(cfg.weights).is_file():
        return error_exit(f"--weights {cfg.weights}: no such file or preset")
    try:
        runtime.select_backend(args.backend)
        cfg = dataclasses.replace(cfg, precision=runtime.resolve_precision(cfg.precision)[0])
    except runtime.RuntimeSettingError as exc:
        return error_exit(exc)
    from epi_orm_keras.weights import WeightsError

    try:
        label_scenes(cfg)
    except (PseudoLabelError, LightFieldError, WeightsError) as exc:
        return error_exit(exc)
    except OSError as exc:
        return error_exit(formats.os_error_line(exc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
