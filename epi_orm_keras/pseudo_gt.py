"""The pseudo-GT folder format: what :mod:`epi_orm_keras.pseudo_labels` writes
and the cache reads as a GT source (``--pseudo-label-dirs``).

One folder per scene::

    <out>/<scene>/tta_median.pfm    float32 (H, W): median of the teacher's symmetric
                                    predictions (NaN off the labelled grid)
    <out>/<scene>/tta_spread.pfm    float32 (H, W): their max - min
    <out>/<scene>/pseudo_gt.pfm     median where spread <= threshold, else NaN
    <out>/<scene>/pseudo_label.json record: the light-field folder (``source``),
                                    the teacher file and its SHA-256, symmetries,
                                    stride, threshold, coverage

The views stay in the light field's own folder; only the labels are written.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from . import formats, hci, lightfield

MEDIAN_FILE = "tta_median.pfm"
SPREAD_FILE = "tta_spread.pfm"
PSEUDO_GT_FILE = "pseudo_gt.pfm"
RECORD_FILE = "pseudo_label.json"


class PseudoLabelError(ValueError):
    """A pseudo-label folder or request that cannot be used; names the file."""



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
    label = formats.read_pfm(folder / PSEUDO_GT_FILE)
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
