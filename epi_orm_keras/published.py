"""Other methods' disparity maps, scored beside this project's weights
(``epi-orm-evaluate --maps``) or used as teacher labels (:mod:`teacher`).

A source is a benchmark submission (``disp_maps/<scene>.pfm`` and
``runtimes/<scene>.txt``, as a folder or a zip) or a folder of
``<scene>.pfm``. A map smaller than the views is centred on them (EPINET
publishes 490x490 maps of 512x512 scenes: pixel (y, x) is the scene's
(y + 11, x + 11)); the pixels it does not cover are NaN.
"""

from __future__ import annotations

import dataclasses
import zipfile
from pathlib import Path

import numpy as np

from .formats import LightFieldError, parse_pfm

MAP_FOLDER, RUNTIME_FOLDER = "disp_maps", "runtimes"


class MapError(LightFieldError):
    """A published map that cannot be scored; the message names the file."""


def place(values: np.ndarray, shape, where) -> np.ndarray:
    """float32 ``shape`` map holding ``values`` centred, NaN around it.

    Raises:
        MapError: larger than ``shape``, or smaller by an odd margin (no centre).
    """
    (h, w), (height, width) = values.shape, tuple(shape)
    if h > height or w > width or (height - h) % 2 or (width - w) % 2:
        raise MapError(f"{where}: map is {w}x{h}, the views are {width}x{height}; a map is the "
                       "views' size or smaller by an even margin (centred)")
    oy, ox = (height - h) // 2, (width - w) // 2
    out = np.full((height, width), np.nan, np.float32)
    out[oy:oy + h, ox:ox + w] = values
    return out


@dataclasses.dataclass(frozen=True)
class MapSource:
    """One method's maps: its ``label`` (the folder or zip name), ``path`` and
    whether it has the submission layout."""

    label: str
    path: Path
    submission: bool

    def _names(self) -> list[str]:
        if self.path.suffix.lower() == ".zip":
            with zipfile.ZipFile(self.path) as archive:
                return archive.namelist()
        return [str(p.relative_to(self.path)) for p in self.path.rglob("*") if p.is_file()]

    def _read(self, name: str) -> bytes | None:
        if self.path.suffix.lower() == ".zip":
            with zipfile.ZipFile(self.path) as archive:
                members = [m for m in archive.namelist() if m.endswith(name)
                           and (m == name or m.endswith("/" + name))]
                return archive.read(members[0]) if members else None
        file = self.path / name
        return file.read_bytes() if file.is_file() else None

    def where(self, scene: str) -> str:
        inner = f"{MAP_FOLDER}/{scene}.pfm" if self.submission else f"{scene}.pfm"
        return f"{self.path}:{inner}" if self.path.suffix.lower() == ".zip" else \
            str(self.path / inner)

    def read(self, scene: str, shape) -> np.ndarray | None:
        """float32 ``shape`` map of ``scene`` placed (:func:`place`), or None
        when the source has no map of it.

        Raises:
            MapError: unreadable, of the wrong size, or without a finite value.
        """
        inner = f"{MAP_FOLDER}/{scene}.pfm" if self.submission else f"{scene}.pfm"
        data = self._read(inner)
        if data is None:
            return None
        try:
            values = parse_pfm(data, self.where(scene))
        except LightFieldError as exc:
            raise MapError(str(exc)) from None
        if values.ndim != 2:
            raise MapError(f"{self.where(scene)}: a colour PFM (PF); a disparity map is 'Pf'")
        if not np.isfinite(values).any():
            raise MapError(f"{self.where(scene)}: no finite disparity (NaN or inf everywhere)")
        return place(values, shape, self.where(scene))

    def runtime(self, scene: str) -> float | None:
        """The seconds ``runtimes/<scene>.txt`` reports, or None."""
        data = self._read(f"{RUNTIME_FOLDER}/{scene}.txt") if self.submission else None
        try:
            return float(data.decode().strip()) if data else None
        except (UnicodeDecodeError, ValueError):
            return None


def open_source(path) -> MapSource:
    """A :class:`MapSource` of a folder or zip.

    Raises:
        MapError: not found, not a zip, or holding no ``.pfm`` map.
    """
    path = Path(path).expanduser()
    if not path.exists():
        raise MapError(f"--maps {path}: no such folder or zip")
    if path.is_file() and not zipfile.is_zipfile(path):
        raise MapError(f"--maps {path}: not a folder or a zip archive")
    label = path.stem if path.is_file() else path.resolve().name
    source = MapSource(label, path, False)
    names = source._names()
    submission = any(n.split("/")[-2:-1] == [MAP_FOLDER] and n.endswith(".pfm") for n in names)
    if not submission and not any(n.endswith(".pfm") and "/" not in n for n in names):
        raise MapError(f"--maps {path}: no maps in it ({MAP_FOLDER}/<scene>.pfm or <scene>.pfm)")
    return MapSource(label, path, submission)
