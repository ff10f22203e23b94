"""Teacher labels: another method's published disparity map of a training
scene without GT, used as that scene's labels (``CacheSettings.label_maps``).

A teacher map is not ground truth and is named as what it is wherever the
scene's labels are described (the cache, the training log, a preset's
metadata). Its pixel (y, x) is the scene's (y + oy, x + ox) with the offset
centring it (EPINET's 490x490 maps of 512x512 scenes sit at 11 px); scene
pixels outside it or inside the scene's reflective-area mask
(:data:`INVALID_AREA_DIR`, the masks EPINET's own training excluded) are
unlabelled (NaN: no patch is centred there).
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np

from . import data_folder, formats, hci, lightfield, published
from .config import CacheSettings
from .hci import CFG_FILE, GT_FILE
from .errors import EpiOrmError

INVALID_AREA_DIR = "additional_invalid_area"
"""Folder of the data root holding ``<scene>/``:data:`INVALID_AREA_FILE`."""

INVALID_AREA_FILE = "input_Cam040_invalid_ver2.png"
"""An RGBA mask of the centre view; alpha > 0 marks a reflective or
transparent region whose disparity a teacher cannot know."""

class TeacherLabelError(EpiOrmError, ValueError):
    """A teacher map that cannot label a scene; the message names the file."""


@dataclasses.dataclass(frozen=True)
class TeacherMap:
    """One teacher map and the training scene it labels.

    Attributes:
        scene: the scene folder (views and parameters.cfg).
        path: the map file (PFM).
        method: who made it: the name of the folder the map lies in.
        sha256: the map file's digest (its provenance in the cache's fingerprint).
        mask: the scene's reflective-area mask file, or None.
    """

    scene: Path
    path: Path
    method: str
    sha256: str
    mask: Path | None

    @property
    def provenance(self) -> str:
        """One line naming the labels as what they are (cache, log, metadata)."""
        return (f"teacher labels: {self.method}'s published map {self.path.name} "
                f"(sha256 {self.sha256[:12]}), not ground truth")


def map_files(settings: CacheSettings) -> list[Path]:
    """The PFM files of ``settings.label_maps`` (a folder gives its ``*.pfm``), resolved.

    Raises:
        TeacherLabelError: a path that is neither a PFM file nor a folder holding one.
    """
    files = []
    for given in settings.label_maps:
        path = Path(given).expanduser()
        if path.is_dir():
            found = sorted(path.resolve().glob("*.pfm"))
            if not found:
                raise TeacherLabelError(f"--label-maps {given}: no .pfm map in this folder")
            files += found
        elif path.is_file() and path.suffix.lower() == ".pfm":
            files.append(path.resolve())
        else:
            raise TeacherLabelError(f"--label-maps {given}: not a .pfm file or a folder of them")
    return files


def teacher_maps(settings: CacheSettings) -> dict[Path, TeacherMap]:
    """``{scene folder: TeacherMap}`` of ``settings.label_maps``, each map named
    ``<scene>.pfm`` after a scene under ``settings.data_dir``.

    A folder of maps may also hold benchmark scenes' maps (EPINET's folder
    holds cotton's): they are refused only when asked for by file; a folder
    gives just the maps of scenes that can be training sources.

    Raises:
        TeacherLabelError: no data folder; a map asked for by file that names a
            benchmark or unknown scene; a scene with its own GT; a scene
            labelled twice.
    """
    files = map_files(settings)
    if files and not settings.data_dir:
        raise TeacherLabelError("--label-maps needs the dataset folder (--data-dir) that holds "
                                "the scenes' views")
    asked = {Path(g).expanduser().resolve() for g in settings.label_maps
             if Path(g).expanduser().is_file()}
    maps = {}
    for path in files:
        name = path.stem
        try:
            hci.check_source_scene(name, "teacher-label source")
            scene = data_folder.find_scene(name, settings.data_dir).resolve()
            hci.check_source_scene(scene.name, "teacher-label source", scene)
        except (hci.HeldOutSceneError, formats.LightFieldError) as exc:
            if path not in asked:
                continue                    # a peer's map in a folder of maps: not a label
            raise TeacherLabelError(f"{path}: {exc}") from None
        if (scene / GT_FILE).is_file():
            raise TeacherLabelError(f"{path}: scene {name!r} has its own ground truth "
                                    f"({scene / GT_FILE}); a teacher map would replace it")
        if scene in maps:
            raise TeacherLabelError(f"{path}: scene {name!r} is labelled twice (also by "
                                    f"{maps[scene].path})")
        mask = Path(settings.data_dir) / INVALID_AREA_DIR / name / INVALID_AREA_FILE
        maps[scene] = TeacherMap(scene, path, path.parent.name,
                                 hashlib.sha256(path.read_bytes()).hexdigest(),
                                 mask if mask.is_file() else None)
    if files and not maps:
        raise TeacherLabelError(f"--label-maps {' '.join(settings.label_maps)}: no map of a "
                                f"training scene without GT under {settings.data_dir}")
    return maps


def teacher_label(teacher: TeacherMap) -> np.ndarray:
    """The scene's float32 (H, W) labels from ``teacher``: the map placed
    centred, NaN outside it and in the reflective-area mask.

    Raises:
        TeacherLabelError: an unreadable map, one larger than the views or not
            centrable (an odd margin), with no finite value, or outside the
            scene's disparity range.
    """
    scene = teacher.scene
    try:
        values = formats.read_pfm(teacher.path)
        params = formats.read_parameters(scene / CFG_FILE)
        centre = lightfield.read_light_field(scene, views=[(hci.CENTRE_VIEW,) * 2], load_gt=False)
    except formats.LightFieldError as exc:
        raise TeacherLabelError(f"{teacher.path}: {exc}") from None
    height, width = centre.shape
    try:
        label = published.place(values, (height, width), teacher.path)
    except published.MapError as exc:
        raise TeacherLabelError(str(exc)) from None
    if not np.isfinite(values).any():
        raise TeacherLabelError(f"{teacher.path}: no finite disparity")
    if teacher.mask is not None:
        try:
            mask = lightfield.read_image(teacher.mask, "invalid-area mask")
        except formats.LightFieldError as exc:
            raise TeacherLabelError(str(exc)) from None
        if mask.ndim != 3 or mask.shape[:2] != (height, width) or mask.shape[2] != 4:
            raise TeacherLabelError(f"{teacher.mask}: an invalid-area mask is an RGBA image of "
                                    f"the views' size {width}x{height}")
        label[mask[..., 3] > 0] = np.nan
    try:                        # after the mask: a teacher's wild values sit in reflections
        lightfield.check_gt_range(label, params, teacher.path)
    except formats.LightFieldError as exc:
        raise TeacherLabelError(str(exc)) from None
    return label
