"""Reading HCI 4D light fields and real captures (:mod:`data_folder` finds them).

A scene folder holds ``input_CamNNN.png`` (NNN = 9 row + column), optionally
``gt_disp_lowres.pfm``, ``parameters.cfg`` and ``mask_*_lowres.png``; a
capture (the Lytro sample) ``<id>_RR_CC.png`` (1-based). Views are addressed
``(row, col)`` from 0, centre (4, 4), as uint8 (H, W, 3) (README "Conventions").
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from .formats import LightFieldError, SceneParameters, read_parameters, read_pfm
from .hci import CFG_FILE, GRID, GT_FILE

_HCI_VIEW = re.compile(r"^input_Cam(\d{3})\.png$")
_CAPTURE_VIEW = re.compile(r"^(.+)_(\d{2})_(\d{2})\.png$")
_MASK = re.compile(r"^mask_(.+)_lowres\.png$")


def has_hci_views(folder: Path) -> bool:
    """Whether ``folder`` holds ``input_CamNNN.png`` views."""
    return any(_HCI_VIEW.match(name) for name in os.listdir(folder))


def is_view_file(name: str) -> bool:
    """True for a view's file name: ``input_CamNNN.png`` or ``<id>_RR_CC.png``."""
    return bool(_HCI_VIEW.match(name) or _CAPTURE_VIEW.match(name))


def cross_views(grid: int = GRID) -> list[tuple[int, int]]:
    """The centre row's views left to right, then the centre column's top to
    bottom: 18 ``(row, col)`` (17 distinct) for grid 9."""
    centre = grid // 2
    return [(centre, c) for c in range(grid)] + [(r, centre) for r in range(grid)]


def all_views(grid: int = GRID) -> list[tuple[int, int]]:
    """All ``grid * grid`` views in row-major order."""
    return [(r, c) for r in range(grid) for c in range(grid)]


# ------------------------------------------------------------------ light fields


@dataclasses.dataclass
class LightField:
    """A light field: ``views`` ``{(row, col): uint8 (H, W, 3)}``, the centre
    view's float32 (H, W) ``gt_disp`` or None, ``params`` (parameters.cfg),
    ``masks`` ``{name: bool (H, W)}``, the source ``path`` (None when
    generated) and the ``grid`` (9)."""

    name: str
    views: dict
    gt_disp: np.ndarray | None = None
    params: SceneParameters = dataclasses.field(default_factory=SceneParameters)
    masks: dict = dataclasses.field(default_factory=dict)
    path: Path | None = None
    grid: int = GRID
    files: dict = dataclasses.field(default_factory=dict)
    """``{(row, col): Path}`` the views were read from (empty when generated)."""

    @property
    def shape(self) -> tuple[int, int]:
        """Spatial size (H, W)."""
        return next(iter(self.views.values())).shape[:2]

    @property
    def centre(self) -> np.ndarray:
        """The centre view (H, W, 3)."""
        c = self.grid // 2
        return self.views[(c, c)]

    def row_stack(self) -> np.ndarray:
        """Centre-row views left to right, (grid, H, W, 3): the horizontal EPIs."""
        c = self.grid // 2
        return np.stack([self._view((c, col)) for col in range(self.grid)])

    def col_stack(self) -> np.ndarray:
        """Centre-column views top to bottom, (grid, H, W, 3): the vertical EPIs."""
        c = self.grid // 2
        return np.stack([self._view((row, c)) for row in range(self.grid)])

    def disparity_range(self) -> tuple[float, float]:
        """(disp_min, disp_max) from parameters.cfg, else from the GT.

        Raises:
            LightFieldError: neither is available.
        """
        if self.params.disp_min is not None and self.params.disp_max is not None:
            return float(self.params.disp_min), float(self.params.disp_max)
        if self.gt_disp is not None:
            finite = self.gt_disp[np.isfinite(self.gt_disp)]
            return float(finite.min()), float(finite.max())
        raise LightFieldError(
            f"{self.path or self.name}: no disparity range (no {CFG_FILE} disp_min/disp_max and no GT)"
        )

    def _view(self, key):
        if key not in self.views:
            raise LightFieldError(
                f"{self.path or self.name}: view {key} (row, col) was not loaded; "
                f"loaded: {sorted(self.views)}"
            )
        return self.views[key]


VIEW_CONVENTION = "grey levels 0-255 as uint8, or float with values in [0, 255]"
"""What a view's pixels are (the network was trained on 8-bit images)."""


def check_views(lf: LightField) -> None:
    """Refuse views the network cannot read as :data:`VIEW_CONVENTION`.

    Raises:
        LightFieldError: a view that is not (H, W, 3) of one size, of another
            dtype, with NaN or inf, outside [0, 255], or float in [0, 1]
            (the other common convention: multiply by 255 first).
    """
    where = lf.path or lf.name
    shape, float_max = None, None
    for key, view in lf.views.items():
        view = np.asarray(view)
        what = f"{where}: view {key}"
        if view.ndim != 3 or view.shape[2] != 3:
            raise LightFieldError(f"{what} has shape {view.shape}; views are (H, W, 3) RGB")
        if shape is not None and view.shape != shape:
            raise LightFieldError(f"{what} is {view.shape}, another view is {shape}")
        shape = view.shape
        if view.dtype == np.uint8:
            continue
        if not np.issubdtype(view.dtype, np.floating):
            raise LightFieldError(f"{what} is {view.dtype}; views are {VIEW_CONVENTION} "
                                  "(a 16-bit image: divide by 257 first)")
        if not np.isfinite(view).all():
            raise LightFieldError(f"{what} holds NaN or inf values")
        low, high = float(view.min()), float(view.max())
        if low < 0 or high > 255:
            raise LightFieldError(f"{what} spans {low:g} to {high:g}; views are {VIEW_CONVENTION}")
        float_max = max(high, float_max or 0.0)
    if float_max is not None and float_max <= 1.0:
        raise LightFieldError(f"{where}: float views in [0, 1]; views are {VIEW_CONVENTION}: "
                              "multiply them by 255 first")


def view_file_name(row: int, col: int, grid: int = GRID) -> str:
    """The HCI file name of view (row, col): ``input_CamNNN.png``, N = row x grid + col."""
    return f"input_Cam{row * grid + col:03d}.png"


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
"""The first 8 bytes of every PNG file."""


def read_image(path: Path, what: str = "image") -> np.ndarray:
    """``imageio.imread`` with its errors as :class:`LightFieldError` naming the file."""
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            head = handle.read(8)
    except FileNotFoundError:
        raise LightFieldError(f"{path}: {what} not found") from None
    except OSError as exc:
        raise LightFieldError(f"{path}: cannot read {what}: {exc.strerror or exc}") from None
    if path.suffix.lower() == ".png" and head != PNG_SIGNATURE:
        real = path.resolve()
        link = f" (a link to {real})" if real != path.absolute() else ""
        raise LightFieldError(f"{path}{link}: cannot read {what}: not a PNG file (a PNG starts "
                              "with the bytes \\x89PNG); damaged or of another format")
    try:
        return iio.imread(path)
    except Exception as exc:  # imageio raises plugin-specific errors
        raise LightFieldError(f"{path}: cannot read {what}: {exc}") from None


def _read_png(path: Path) -> np.ndarray:
    image = read_image(path)
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 2)):
        kind = "grayscale" if image.ndim == 2 or image.shape[2] == 1 else "grayscale + alpha"
        raise LightFieldError(f"{path}: a {kind} image ({_channels(image)}); EPI-ORM needs RGB "
                              "views (3 channels, or RGBA whose alpha is dropped)")
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise LightFieldError(f"{path}: expected an RGB image, got shape {image.shape}")
    if image.dtype != np.uint8:
        raise LightFieldError(f"{path}: expected 8-bit pixels, got {image.dtype}")
    return np.ascontiguousarray(image[:, :, :3])


def _channels(image: np.ndarray) -> str:
    count = 1 if image.ndim == 2 else image.shape[2]
    return f"{count} channel{'s' if count != 1 else ''}, shape {image.shape}"


def _read_mask(path: Path, expected) -> np.ndarray:
    """An evaluation mask PNG as bool (H, W) (any channel layout; nonzero = inside)."""
    mask = read_image(path, "mask image")
    mask = mask[..., 0] if mask.ndim == 3 else mask
    if mask.shape != tuple(expected):
        raise LightFieldError(f"{path}: mask is {mask.shape}, views are {tuple(expected)}")
    return mask > 0


GT_RANGE_MARGIN = 1.0
"""How far (px) a GT value may lie outside its scene's disp_min..disp_max
(every scene's GT here lies inside it)."""


def check_gt_range(gt: np.ndarray, params: SceneParameters, path) -> None:
    """Raise LightFieldError for finite GT values more than
    :data:`GT_RANGE_MARGIN` outside the scene's ``disp_min..disp_max``."""
    if params.disp_min is None or params.disp_max is None:
        return
    finite = gt[np.isfinite(gt)]
    if not finite.size:
        return
    lo, hi = float(finite.min()), float(finite.max())
    if lo < params.disp_min - GT_RANGE_MARGIN or hi > params.disp_max + GT_RANGE_MARGIN:
        outside = int(((finite < params.disp_min - GT_RANGE_MARGIN)
                       | (finite > params.disp_max + GT_RANGE_MARGIN)).sum())
        raise LightFieldError(
            f"{path}: values {lo:.3g} to {hi:.3g} px, but {CFG_FILE} gives the range "
            f"{params.disp_min:g} to {params.disp_max:g} (+-{GT_RANGE_MARGIN:g} allowed; "
            f"{outside} pixels outside): the file is damaged or belongs to another scene")


def read_light_field(path, views="cross", load_gt: bool = True) -> LightField:
    """A :class:`LightField` from a scene folder (HCI layout or capture).

    Args:
        path: scene folder.
        views: "cross" (the 17 EPI-ORM needs), "all", or ``(row, col)`` pairs.
        load_gt: read the GT and masks when present.

    Raises:
        LightFieldError: a missing folder or view (all named), or images of
            different sizes or not parameters.cfg's.
    """
    path = Path(path)
    if not path.is_dir():
        raise LightFieldError(f"{path}: light-field folder not found")
    names = sorted(os.listdir(path))
    if views == "cross":
        wanted = list(dict.fromkeys(cross_views()))
    elif views == "all":
        wanted = all_views()
    else:
        wanted = [tuple(int(i) for i in v) for v in views]
    files = _locate_views(path, names, wanted)

    params = SceneParameters()
    if CFG_FILE in names:
        params = read_parameters(path / CFG_FILE)
    images = {key: _read_png(file) for key, file in files.items()}

    expected = None
    if params.image_resolution_x_px and params.image_resolution_y_px:
        expected = (params.image_resolution_y_px, params.image_resolution_x_px)
        source = f"{CFG_FILE} (image_resolution_y_px x image_resolution_x_px)"
    else:
        expected = images[wanted[0]].shape[:2]
        source = files[wanted[0]].name
    for key, image in images.items():
        if image.shape[:2] != expected:
            raise LightFieldError(
                f"{files[key]}: image size {image.shape[1]}x{image.shape[0]} (WxH) differs from "
                f"{expected[1]}x{expected[0]} given by {source}"
            )

    gt, masks = None, {}
    if load_gt:
        if GT_FILE in names:
            gt = read_pfm(path / GT_FILE)
            if gt.shape != expected:
                raise LightFieldError(
                    f"{path / GT_FILE}: disparity map is {gt.shape[1]}x{gt.shape[0]}, views are "
                    f"{expected[1]}x{expected[0]}"
                )
            check_gt_range(gt, params, path / GT_FILE)
        for name in names:
            match = _MASK.match(name)
            if match:
                masks[match.group(1)] = _read_mask(path / name, expected)
    return LightField(name=path.name, views=images, gt_disp=gt, params=params, masks=masks,
                      path=path, files=files)


def _capture_shift(path: Path, capture: dict) -> int:
    """How far the network's 9x9 grid sits inside a capture's square grid:
    its centre view is the grid's (an 11x11 capture's is RR_CC = 06_06).

    Raises:
        LightFieldError: a grid smaller than 9 views per direction, or of even
            size (no centre view).
    """
    rows = 1 + max(r for r, _ in capture)
    cols = 1 + max(c for _, c in capture)
    size = max(rows, cols)
    if min(rows, cols) < GRID:
        raise LightFieldError(f"{path}: a {rows}x{cols} grid of views; the network reads "
                              f"{GRID} views per direction (the {GRID}x{GRID} cross around the "
                              "centre view), so a capture needs at least that many")
    if rows != cols or size % 2 == 0:
        raise LightFieldError(f"{path}: a {rows}x{cols} grid of views has no centre view; "
                              "captures are read from an odd square grid (9x9, 11x11, ...)")
    return size // 2 - GRID // 2


def source_files(path) -> list[Path]:
    """The files a scene's training data are read from: its 17 cross views,
    whatever their naming (HCI or capture), and its GT and parameters.cfg
    where present (what a cache's fingerprint hashes).

    Raises:
        LightFieldError: views missing (named).
    """
    path = Path(path)
    names = sorted(os.listdir(path))
    files = list(_locate_views(path, names, list(dict.fromkeys(cross_views()))).values())
    return files + [path / n for n in (GT_FILE, CFG_FILE) if n in names]


def _locate_views(path: Path, names: list[str], wanted) -> dict:
    """Map each wanted (row, col) to its file in an HCI or capture folder."""
    hci = {int(m.group(1)): name for name in names if (m := _HCI_VIEW.match(name))}
    capture = {}
    for name in names:
        m = _CAPTURE_VIEW.match(name)
        if m:
            capture[(int(m.group(2)) - 1, int(m.group(3)) - 1)] = name
    if hci:
        found = {key: path / hci[key[0] * GRID + key[1]] for key in wanted
                 if key[0] * GRID + key[1] in hci}
        describe = lambda key: view_file_name(*key)  # noqa: E731
    elif capture:
        shift = _capture_shift(path, capture)
        found = {key: path / capture[(key[0] + shift, key[1] + shift)] for key in wanted
                 if (key[0] + shift, key[1] + shift) in capture}
        prefix = _CAPTURE_VIEW.match(next(iter(capture.values()))).group(1)
        describe = lambda key: (f"{prefix}_{key[0] + shift + 1:02d}_"  # noqa: E731
                                f"{key[1] + shift + 1:02d}.png")
    else:
        raise LightFieldError(
            f"{path}: no light-field views found (expected input_CamNNN.png or <id>_RR_CC.png)"
        )
    missing = [key for key in wanted if key not in found]
    if missing:
        listed = ", ".join(describe(key) for key in missing)
        raise LightFieldError(f"{path}: missing {len(missing)} view(s): {listed}")
    return found
