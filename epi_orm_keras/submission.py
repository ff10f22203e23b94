"""The HCI benchmark's submission: ``disp_maps/<scene>.pfm`` and
``runtimes/<scene>.txt`` for its scenes, in one zip, checked before it is written."""

from __future__ import annotations

import io
import math
import zipfile
from pathlib import Path

import numpy as np

from .formats import read_pfm, write_atomic
from .hci import SUBMISSION_SCENES, SUBMISSION_SHAPE
from .errors import EpiOrmError


class SubmissionError(EpiOrmError, ValueError):
    """A submission that the benchmark would reject; the message names the file."""


def check_scene_names(scenes) -> None:
    """Refuse scenes the benchmark does not score (before any prediction).

    Raises:
        SubmissionError: no scene, or one outside :data:`hci.SUBMISSION_SCENES`.
    """
    if not scenes:
        raise SubmissionError("no scene to submit")
    for scene in scenes:
        if scene not in SUBMISSION_SCENES:
            raise SubmissionError(f"scene {scene!r} is not one the benchmark scores "
                                  f"({', '.join(SUBMISSION_SCENES)})")


def scenes_in(out_dir) -> list[str]:
    """The scenes an evaluation folder holds maps of (``disp_maps/<scene>.pfm``)."""
    return sorted(p.stem for p in (Path(out_dir) / "disp_maps").glob("*.pfm"))


def check_files(out_dir, scenes) -> None:
    """Check the submission files of ``scenes`` under an evaluation folder.

    Raises:
        SubmissionError: a scene the benchmark does not score, a missing file,
            a map that is not 512x512 float32 or holds a non-finite value, or
            a runtime that is not a positive number of seconds.
    """
    out_dir = Path(out_dir)
    check_scene_names(scenes)
    for scene in scenes:
        pfm = out_dir / "disp_maps" / f"{scene}.pfm"
        txt = out_dir / "runtimes" / f"{scene}.txt"
        for path in (pfm, txt):
            if not path.is_file():
                raise SubmissionError(f"{path}: missing")
        disp = read_pfm(pfm)
        if disp.shape != SUBMISSION_SHAPE or disp.dtype != np.float32:
            raise SubmissionError(f"{pfm}: a {'x'.join(map(str, disp.shape))} {disp.dtype} map; "
                                  f"the benchmark takes {SUBMISSION_SHAPE[0]}x"
                                  f"{SUBMISSION_SHAPE[1]} float32")
        bad = int((~np.isfinite(disp)).sum())
        if bad:
            raise SubmissionError(f"{pfm}: {bad} pixels are not finite")
        text = txt.read_text(encoding="utf-8", errors="replace").strip()
        try:
            seconds = float(text)
        except ValueError:
            seconds = math.nan
        if not (math.isfinite(seconds) and seconds > 0):
            raise SubmissionError(f"{txt}: {text[:40]!r} is not a positive number of seconds")


def write_submission(out_dir, scenes, path) -> list[str]:
    """Check (:func:`check_files`) and zip the submission of ``scenes``, atomically.

    Returns:
        The benchmark's scenes the zip lacks.

    Raises:
        SubmissionError: see :func:`check_files`.
        OSError: the zip cannot be written.
    """
    out_dir = Path(out_dir)
    scenes = sorted(dict.fromkeys(scenes))
    check_files(out_dir, scenes)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for scene in scenes:
            for folder, suffix in (("disp_maps", ".pfm"), ("runtimes", ".txt")):
                archive.write(out_dir / folder / f"{scene}{suffix}", f"{folder}/{scene}{suffix}")
    write_atomic(Path(path), buffer.getvalue())
    return [scene for scene in SUBMISSION_SCENES if scene not in scenes]
