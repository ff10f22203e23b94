"""The pseudo-label folder format: what :mod:`.pseudo_labels` writes. Each
scene is a scene folder in the HCI layout, so the core trains on it as a
scene with a partial GT (``train.py --extra-scenes OUT/*``)::

    <out>/<scene>/input_CamNNN.png      links to the light field's views
    <out>/<scene>/parameters.cfg        link to its parameters (when it has one)
    <out>/<scene>/gt_disp_lowres.pfm    the pseudo GT: the median where the
                                        spread <= threshold, NaN elsewhere
    <out>/<scene>/tta_median.pfm        float32 (H, W): median of the teacher's
                                        symmetric predictions (NaN off the grid)
    <out>/<scene>/tta_spread.pfm        float32 (H, W): their max - min
    <out>/<scene>/pseudo_label.json     record: the light-field folder
                                        (``source``), the teacher and its SHA-256,
                                        symmetries, stride, threshold, coverage
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from epi_orm_keras import hci, lightfield
from epi_orm_keras.hci import CFG_FILE

MEDIAN_FILE = "tta_median.pfm"
SPREAD_FILE = "tta_spread.pfm"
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
        PseudoLabelError: the record is missing or unreadable.
    """
    record_file = Path(folder) / RECORD_FILE
    if not record_file.is_file():
        raise PseudoLabelError(f"{folder}: no {RECORD_FILE} (not a pseudo-label scene folder)")
    try:
        record = json.loads(record_file.read_text())
        str(record["source"])
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise PseudoLabelError(f"{record_file}: unreadable record ({exc})") from None
    return record


def link_views(source, scene_dir) -> None:
    """Symbolic links in ``scene_dir`` to the light field's cross views and
    ``parameters.cfg`` in ``source`` (absolute), so that ``scene_dir`` is a
    scene folder in the HCI layout without copying the images.

    Raises:
        OSError: a link cannot be made (the message names it).
    """
    source, scene_dir = Path(source).resolve(), Path(scene_dir)
    scene_dir.mkdir(parents=True, exist_ok=True)
    names = [p.name for p in source.iterdir() if lightfield.is_view_file(p.name)]
    names += [CFG_FILE] if (source / CFG_FILE).is_file() else []
    for name in names:
        link = scene_dir / name
        if link.is_symlink() or link.exists():
            if link.resolve() == source / name:
                continue
            link.unlink()
        os.symlink(source / name, link)


def check_source(name: str, path=None) -> None:
    """:func:`hci.check_source_scene` as a :class:`PseudoLabelError`."""
    try:
        hci.check_source_scene(name, "pseudo-label source", path)
    except hci.HeldOutSceneError as exc:
        raise PseudoLabelError(str(exc)) from None
