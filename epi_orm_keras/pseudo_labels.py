"""Pseudo ground truth for light fields without GT: self-training labels from
a teacher's test-time symmetries.

A deviation from the paper (which trains on the 16 scenes with GT only): the
teacher predicts every labelled pixel from the 8 disparity-preserving
symmetric copies of its patch pair (:data:`augment.SYMMETRIES`, as
``evaluate.py --tta``); the median of the 8 is the label where their spread
(max - min) is at most ``threshold`` pixels, NaN elsewhere. Where the copies
agree the median is several times more accurate than the single prediction
(RESULTS.md, "Self-training"), so these scenes add real textures and geometry
to the supervision.

One folder per scene under the output folder (the format:
:mod:`epi_orm_keras.pseudo_gt`), which ``train.py --pseudo-label-dirs`` gives
to the cache as a GT source.

Scenes already labelled by the same teacher, symmetries and stride are not
predicted again (an interrupted run resumes; a new ``--threshold`` only
re-thresholds). Run:

    python -m epi_orm_keras.pseudo_labels --out runs/pseudo --scenes greek kitchen rosemary vinyl
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from . import formats, lightfield
from .config import PseudoLabelConfig
from .lightfield import LightFieldError
from .pseudo_gt import (MEDIAN_FILE, PSEUDO_GT_FILE, RECORD_FILE, SPREAD_FILE, PseudoLabelError,
                        check_source, coverage, file_sha256, grid_pixels, pseudo_gt)

def teacher_maps(model, stacks, stride: int = 1, batch_size: int = 512, symmetries=None,
                 progress: bool = True):
    """Median and spread of the teacher's predictions for the symmetric copies.

    Args:
        model: the teacher (pass it through :func:`inference.inference_model`).
        stacks: :class:`epi.EPIStacks` of the light field, in the teacher's order.
        stride: every ``stride``-th pixel (:func:`grid_pixels`); others stay NaN.
        batch_size: model batch.
        symmetries: default all 8 of :data:`augment.SYMMETRIES`.
        progress: a Keras progress bar.

    Returns:
        (median, spread): float32 (H, W) each.
    """
    import keras

    from .augment import SYMMETRIES
    from .epi import cut_patch_pairs
    from .inference import symmetric_predictions

    symmetries = SYMMETRIES if symmetries is None else symmetries
    median = np.full(stacks.shape, np.nan, np.float32)
    spread = np.full(stacks.shape, np.nan, np.float32)
    ys, xs = grid_pixels(stacks.shape, stride)
    bar = keras.utils.Progbar(ys.size) if progress else None
    chunk = 4 * batch_size
    for start in range(0, ys.size, chunk):
        y, x = ys[start:start + chunk], xs[start:start + chunk]
        px, py = cut_patch_pairs(stacks, y, x)
        preds = symmetric_predictions(model, px, py, batch_size, symmetries, stacks.input_y_order)
        median[y, x] = np.median(preds, axis=0)
        spread[y, x] = preds.max(axis=0) - preds.min(axis=0)
        if bar is not None:
            bar.add(y.size)
    return median, spread


def _sources(cfg: PseudoLabelConfig) -> list:
    """(name, folder) of every requested scene, checked before any prediction."""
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
    for name, folder in sources:
        check_source(name, folder)
    names = [name for name, _ in sources]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise PseudoLabelError(f"scene names given twice: {twice} (each gets the folder "
                               f"{cfg.out}/<name>); rename one of the folders")
    if not sources:
        raise PseudoLabelError("nothing to label: give --scenes or --lf-dirs")
    return sources


def label_scenes(cfg: PseudoLabelConfig, log=print) -> list:
    """Pseudo-label every scene of ``cfg`` (see the module docstring).

    Returns:
        The records written, one per scene.

    Raises:
        PseudoLabelError, LightFieldError, WeightsError: bad input, before any
            prediction.
    """
    from . import augment, epi, inference, runtime
    from .weights import load_model_file

    sources = _sources(cfg)
    out = Path(cfg.out)
    formats.check_output_dir(out, "--out")
    teacher_sha = file_sha256(cfg.weights)
    model, model_cfg, _ = load_model_file(cfg.weights)
    fast = inference.inference_model(model, dtype=runtime.dtype_policy_name(cfg.precision))
    symmetries = [list(s) for s in augment.SYMMETRIES]
    records = []
    for name, folder in sources:
        scene_dir = out / name
        previous = _previous_maps(scene_dir, teacher_sha, symmetries, cfg.stride, folder)
        if previous is None:
            log(f"pseudo-labels: {name}: teacher with {len(symmetries)} symmetries, stride "
                f"{cfg.stride}")
            lf = lightfield.read_light_field(folder, load_gt=False)
            stacks = epi.stacks_from_light_field(lf, model_cfg.patch)
            median, spread = teacher_maps(fast, stacks, cfg.stride, cfg.batch_size, symmetries)
            formats.write_pfm(scene_dir / MEDIAN_FILE, median)
            formats.write_pfm(scene_dir / SPREAD_FILE, spread)
        else:
            log(f"pseudo-labels: {name}: teacher maps of an earlier run reused")
            median, spread = previous
        label = pseudo_gt(median, spread, cfg.threshold)
        formats.write_pfm(scene_dir / PSEUDO_GT_FILE, label)
        record = {"scene": name, "source": str(Path(folder).resolve()),
                  "teacher": str(cfg.weights), "teacher_sha256": teacher_sha,
                  "teacher_input_y_order": model_cfg.input_y_order,
                  "symmetries": symmetries, "stride": cfg.stride, "threshold": cfg.threshold,
                  "precision": cfg.precision, "coverage": coverage(label, cfg.stride),
                  "labelled_pixels": int(np.isfinite(label).sum())}
        formats.write_atomic(scene_dir / RECORD_FILE, json.dumps(record, indent=2).encode())
        log(f"pseudo-labels: {name}: {record['labelled_pixels']} pixels labelled "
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
    from . import cli, runtime

    parser = argparse.ArgumentParser(prog="python -m epi_orm_keras.pseudo_labels",
                                     description=__doc__.split("\n\n")[0])
    cli.add_config_arguments(parser, PseudoLabelConfig, "pseudo-labelling")
    parser.add_argument("--backend", choices=runtime.BACKENDS, default=None)
    args = parser.parse_args(argv)
    cli.check_config_arguments(parser, args, PseudoLabelConfig)
    cfg = PseudoLabelConfig(**cli.given_values(args, PseudoLabelConfig))
    if not Path(cfg.weights).is_file():
        print(f"error: --weights {cfg.weights}: file not found", file=sys.stderr)
        return 2
    try:
        runtime.select_backend(args.backend)
    except runtime.RuntimeSettingError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from .weights import WeightsError

    try:
        label_scenes(cfg)
    except (PseudoLabelError, LightFieldError, WeightsError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
