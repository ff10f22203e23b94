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

One folder per scene under the output folder, which ``--pseudo-label-dirs``
gives to the cache as a GT source (:mod:`epi_orm_keras.cache`)::

    <out>/<scene>/tta_median.pfm    float32 (H, W): median of the copies (NaN off the grid)
    <out>/<scene>/tta_spread.pfm    float32 (H, W): max - min of the copies
    <out>/<scene>/pseudo_gt.pfm     median where spread <= threshold, else NaN
    <out>/<scene>/pseudo_label.json record: the light-field folder, the teacher
                                    file and its SHA-256, symmetries, stride,
                                    threshold, coverage

Scenes already labelled by the same teacher, symmetries and stride are not
predicted again (an interrupted run resumes; a new ``--threshold`` only
re-thresholds). Run:

    python -m epi_orm_keras.pseudo_labels --out runs/pseudo --scenes greek kitchen rosemary vinyl
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from . import hci, lightfield
from .lightfield import LightFieldError

MEDIAN_FILE = "tta_median.pfm"
SPREAD_FILE = "tta_spread.pfm"
PSEUDO_GT_FILE = "pseudo_gt.pfm"
RECORD_FILE = "pseudo_label.json"

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "epi_orm_hci.keras"


class PseudoLabelError(ValueError):
    """A pseudo-label folder or request that cannot be used; names the file."""


@dataclasses.dataclass(frozen=True)
class PseudoLabelConfig:
    """Settings of one pseudo-labelling run (the CLI's flags).

    Attributes:
        out: folder of the per-scene label folders.
        weights: the teacher (.keras or the authors' Keras-2 file).
        scenes: scene names under ``data_dir`` (never test scenes).
        lf_dirs: light-field folders given directly (a user's captures).
        data_dir: HCI root ($EPI_ORM_DATA when not given).
        threshold: largest spread (px) of the 8 copies that is labelled.
        stride: label every ``stride``-th pixel along both axes (1: all).
        batch_size: model batch.
        precision: fp32 or bf16 compute for the teacher.
    """

    out: str = dataclasses.field(default="runs/pseudo", metadata={
        "help": "output folder (one folder per scene; give it to train.py --pseudo-label-dirs)"})
    weights: str = dataclasses.field(default=str(DEFAULT_WEIGHTS), metadata={
        "help": "teacher weights (.keras or the authors' Keras-2 .hdf5)"})
    scenes: tuple = dataclasses.field(default=("greek", "kitchen", "rosemary", "vinyl"), metadata={
        "help": "scene names under --data-dir (never test scenes)", "nargs": "*"})
    lf_dirs: tuple = dataclasses.field(default=(), metadata={
        "help": "light-field folders to label (HCI layout or NNNN_RR_CC.png captures)",
        "nargs": "*"})
    data_dir: str | None = dataclasses.field(default=None, metadata={
        "help": "HCI root ($EPI_ORM_DATA when not given)", "type": str})
    threshold: float = dataclasses.field(default=0.1, metadata={
        "help": "largest spread (max - min, px) of the 8 symmetric predictions that is "
                "labelled", "positive": True})
    stride: int = dataclasses.field(default=1, metadata={
        "help": "label every STRIDE-th pixel along both axes", "min": 1})
    batch_size: int = dataclasses.field(default=512, metadata={"help": "model batch", "min": 1})
    precision: str = dataclasses.field(default="fp32", metadata={
        "help": "teacher compute precision", "choices": ("fp32", "bf16")})


def file_sha256(path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def grid_pixels(shape, stride: int):
    """Row-major (ys, xs) of every ``stride``-th pixel, offset ``stride // 2``
    so that the grid is centred in each stride x stride cell."""
    height, width = shape
    ys, xs = np.mgrid[stride // 2:height:stride, stride // 2:width:stride]
    return ys.ravel(), xs.ravel()


def teacher_maps(model, stacks, stride: int = 1, batch_size: int = 512, symmetries=None,
                 progress: bool = True):
    """Median and spread of the teacher's predictions for the symmetric copies.

    Args:
        model: the teacher (pass it through :func:`evaluation.inference_model`).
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
    from .evaluation import symmetric_predictions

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


def pseudo_gt(median: np.ndarray, spread: np.ndarray, threshold: float) -> np.ndarray:
    """``median`` where ``spread <= threshold``, NaN elsewhere (float32 (H, W))."""
    keep = np.isfinite(median) & (spread <= threshold)
    return np.where(keep, median, np.float32(np.nan)).astype(np.float32)


def coverage(label: np.ndarray, stride: int) -> float:
    """Share of the grid's pixels (:func:`grid_pixels`) that carry a label."""
    ys, xs = grid_pixels(label.shape, stride)
    return float(np.isfinite(label[ys, xs]).mean())


def read_record(folder) -> dict:
    """The record of a pseudo-label scene folder.

    Raises:
        PseudoLabelError: the record or the pseudo GT is missing or unreadable,
            or its light-field folder no longer exists.
    """
    folder = Path(folder)
    record_file = folder / RECORD_FILE
    if not record_file.is_file():
        raise PseudoLabelError(f"{folder}: no {RECORD_FILE} (not a pseudo-label scene folder)")
    try:
        record = json.loads(record_file.read_text())
        source = Path(record["source"])
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise PseudoLabelError(f"{record_file}: unreadable record ({exc})") from None
    if not (folder / PSEUDO_GT_FILE).is_file():
        raise PseudoLabelError(f"{folder}: no {PSEUDO_GT_FILE}")
    if not source.is_dir():
        raise PseudoLabelError(f"{record_file}: light-field folder {source} not found")
    return record


def pseudo_scene_folders(root) -> list:
    """The scene folders (holding :data:`RECORD_FILE`) of a pseudo-label output folder.

    Raises:
        PseudoLabelError: ``root`` missing or holding no such folder.
    """
    root = Path(root)
    if not root.is_dir():
        raise PseudoLabelError(f"{root}: pseudo-label folder not found")
    found = [p for p in sorted(root.iterdir()) if p.is_dir() and (p / RECORD_FILE).is_file()]
    if not found:
        raise PseudoLabelError(f"{root}: no scene folder with {RECORD_FILE} in it")
    return found


def load_pseudo_light_field(folder) -> lightfield.LightField:
    """The light field of a pseudo-label scene folder with its pseudo GT as ``gt_disp``.

    Raises:
        PseudoLabelError: see :func:`read_record`; a pseudo GT of another size;
            a test scene as the source.
    """
    folder = Path(folder)
    record = read_record(folder)
    source = Path(record["source"])
    check_source(source.name, source)
    lf = lightfield.read_light_field(source, load_gt=False)
    label = lightfield.read_pfm(folder / PSEUDO_GT_FILE)
    if label.shape != lf.shape:
        raise PseudoLabelError(f"{folder / PSEUDO_GT_FILE}: {label.shape[1]}x{label.shape[0]} "
                               f"map for the {lf.shape[1]}x{lf.shape[0]} views of {source}")
    return dataclasses.replace(lf, name=folder.name, gt_disp=label.astype(np.float32))


def check_source(name: str, path=None) -> None:
    """:func:`hci.check_source_scene` as a :class:`PseudoLabelError`."""
    try:
        hci.check_source_scene(name, "pseudo-label source", path)
    except hci.HeldOutSceneError as exc:
        raise PseudoLabelError(str(exc)) from None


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
    from . import augment, epi, evaluation, runtime
    from .weights import load_model_file

    sources = _sources(cfg)
    out = Path(cfg.out)
    lightfield.check_output_dir(out, "--out")
    teacher_sha = file_sha256(cfg.weights)
    runtime.set_precision(cfg.precision)
    model, model_cfg, _ = load_model_file(cfg.weights)
    fast = evaluation.inference_model(model)
    symmetries = [list(s) for s in augment.SYMMETRIES]
    records = []
    for name, folder in sources:
        lf = lightfield.read_light_field(folder, load_gt=False)
        scene_dir = out / name
        previous = _previous_maps(scene_dir, teacher_sha, symmetries, cfg.stride, folder)
        if previous is None:
            log(f"pseudo-labels: {name}: teacher with {len(symmetries)} symmetries, stride "
                f"{cfg.stride}")
            stacks = epi.stacks_from_light_field(lf, model_cfg.patch)
            median, spread = teacher_maps(fast, stacks, cfg.stride, cfg.batch_size, symmetries)
            lightfield.write_pfm(scene_dir / MEDIAN_FILE, median)
            lightfield.write_pfm(scene_dir / SPREAD_FILE, spread)
        else:
            log(f"pseudo-labels: {name}: teacher maps of an earlier run reused")
            median, spread = previous
        label = pseudo_gt(median, spread, cfg.threshold)
        lightfield.write_pfm(scene_dir / PSEUDO_GT_FILE, label)
        record = {"scene": name, "source": str(Path(folder).resolve()),
                  "teacher": str(cfg.weights), "teacher_sha256": teacher_sha,
                  "teacher_input_y_order": model_cfg.input_y_order,
                  "symmetries": symmetries, "stride": cfg.stride, "threshold": cfg.threshold,
                  "precision": cfg.precision, "coverage": coverage(label, cfg.stride),
                  "labelled_pixels": int(np.isfinite(label).sum())}
        lightfield.write_atomic(scene_dir / RECORD_FILE, json.dumps(record, indent=2).encode())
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
        return (lightfield.read_pfm(scene_dir / MEDIAN_FILE),
                lightfield.read_pfm(scene_dir / SPREAD_FILE))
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
    runtime.select_backend(args.backend)
    from .weights import WeightsError

    try:
        label_scenes(cfg)
    except (PseudoLabelError, LightFieldError, WeightsError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
