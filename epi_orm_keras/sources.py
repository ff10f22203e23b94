"""Where a patch cache's data come from: the training, validation and texture
sources of :class:`config.CacheSettings`, each training source's
:class:`SourceKind`, the guards on them, and the cache's fingerprint.
"""

from __future__ import annotations

import enum
import hashlib
from pathlib import Path

import numpy as np

from . import data_folder, formats, hci, lightfield, teacher
from .config import CacheSettings
from .hci import CFG_FILE, GT_FILE
from .errors import EpiOrmError

class SourceKind(enum.StrEnum):
    """What a training source's labels are, stored with each cached scene."""

    GT = "gt"                 # finite at every pixel (the paper's training scenes)
    PARTIAL = "partial"       # NaN at unlabelled pixels, where no patch is centred
    NONE = "none"             # no GT file: trained on only through an input loss


class CacheError(EpiOrmError, ValueError):
    """A missing, stale, truncated or corrupt cache, or a source that cannot be
    used; the message names the file."""


def source_kind(scene: Path) -> SourceKind:
    """The kind of a training scene folder, from its GT file (checked against
    its parameters and views' size on the way).

    Raises:
        CacheError: bad parameters, an unreadable GT, a GT of another size,
            with no finite value, or outside the scene's disparity range.
    """
    scene = Path(scene)
    gt_file = scene / GT_FILE
    try:
        params = (formats.read_parameters(scene / CFG_FILE) if (scene / CFG_FILE).is_file()
                  else formats.SceneParameters())
        if not gt_file.is_file():
            return SourceKind.NONE
        gt = formats.read_pfm(gt_file)
    except formats.LightFieldError as exc:
        raise CacheError(str(exc)) from None
    size = (params.image_resolution_y_px, params.image_resolution_x_px)
    if None in size:                      # no size in parameters.cfg: the centre view's header
        import imageio.v3 as iio

        view = scene / lightfield.view_file_name(hci.CENTRE_VIEW, hci.CENTRE_VIEW)
        size = iio.improps(view).shape[:2] if view.is_file() else gt.shape
    if gt.shape != tuple(size):
        raise CacheError(f"{gt_file}: disparity map is {gt.shape[1]}x{gt.shape[0]}, views are "
                         f"{size[1]}x{size[0]}")
    finite = np.isfinite(gt)
    if not finite.any():
        raise CacheError(f"{gt_file}: no finite disparity; a scene without labels has no "
                         f"{GT_FILE} at all")
    try:
        lightfield.check_gt_range(gt, params, gt_file)
    except formats.LightFieldError as exc:
        raise CacheError(str(exc)) from None
    return SourceKind.GT if finite.all() else SourceKind.PARTIAL


def training_scenes(settings: CacheSettings) -> dict:
    """``{folder: SourceKind}`` of the training scenes: ``additional/*`` with a
    GT, the scenes of ``settings.label_maps`` (partial: :mod:`teacher`), then
    ``settings.extra_scenes`` in the order given. Decided once per start and
    passed on (each call reads every scene's GT).

    Raises:
        CacheError: a test scene among them; an extra scene folder that is
            missing or has no views; a name taken twice (both folders named);
            a teacher map that cannot label its scene.
    """
    scenes = {scene: source_kind(scene) for scene in _additional_scenes(settings)}
    try:
        for scene, labels in teacher.teacher_maps(settings).items():
            teacher.teacher_label(labels)    # refused now, not mid-build
            scenes[scene] = SourceKind.PARTIAL
    except teacher.TeacherLabelError as exc:
        raise CacheError(str(exc)) from None
    for scene in map(Path, settings.extra_scenes):
        if not scene.is_dir():
            raise CacheError(f"--extra-scenes {scene}: scene folder not found")
        if not any(lightfield.is_view_file(n) for n in (p.name for p in scene.iterdir())):
            raise CacheError(f"--extra-scenes {scene}: no light-field views in it (expected "
                             "input_CamNNN.png or <id>_RR_CC.png)")
        check_source(scene.name, "training scene", scene)
        scenes[scene] = source_kind(scene)
    seen = {}
    for scene in scenes:
        if scene.name in seen:
            raise CacheError(f"training scene name {scene.name!r} is taken twice: {seen[scene.name]} "
                             f"and {scene}; each scene is stored under its name, rename one")
        seen[scene.name] = scene
    return scenes


def _additional_scenes(settings: CacheSettings) -> list:
    root = Path(settings.data_dir or "") / "additional"
    if not settings.data_dir or not root.is_dir():
        return []
    found = [scene for scene in sorted(root.iterdir()) if (scene / GT_FILE).is_file()]
    for scene in found:
        check_source(scene.name, "training scene", scene)
    return found


def texture_images(settings: CacheSettings) -> list:
    """Centre views of ``settings.texture_scenes`` found under the data folder."""
    textures = []
    for name in settings.texture_scenes:
        check_source(name, "texture scene")
        if settings.data_dir is None:
            continue
        try:
            found = data_folder.find_scene(name, settings.data_dir)
        except formats.LightFieldError:
            continue
        check_source(name, "texture scene", found)        # a spelling that reaches a held-out scene
        try:
            lf = lightfield.read_light_field(found, views=[(4, 4)], load_gt=False)
        except formats.LightFieldError:
            continue
        textures.append(lf.centre)
    return textures


def check_source(name: str, role: str, path=None) -> None:
    """:func:`hci.check_source_scene` as a :class:`CacheError`."""
    try:
        hci.check_source_scene(name, role, path)
    except hci.HeldOutSceneError as exc:
        raise CacheError(str(exc)) from None


def validation_scenes(settings: CacheSettings) -> list:
    """The real scene folders of ``settings.val_scenes``.

    Raises:
        CacheError: a test scene, or one that is not found.
    """
    twice = sorted({name for name in settings.val_scenes if settings.val_scenes.count(name) > 1})
    if twice:
        raise CacheError(f"--val-scenes names {', '.join(twice)} twice; each validation scene "
                         "is stored once under its name")
    found = []
    for name in settings.val_scenes:
        if name == "synthetic":
            continue
        check_source(name.split("/")[-1], "validation scene")
        if settings.data_dir is None:
            raise CacheError(f"validation scene {name!r} needs a dataset folder (data_dir)")
        try:
            scene = data_folder.find_scene(name, settings.data_dir)
        except formats.LightFieldError as exc:
            raise CacheError(f"validation scene: {exc}") from None
        check_source(name, "validation scene", scene)
        found.append(scene)
    return found


HOLDOUT_SUFFIX = "_holdout"
"""Ends the validation source of a scene's held-out band (:func:`holdout_name`)."""


def holdout_name(scene: str) -> str:
    """The validation source that holds ``scene``'s held-out bottom rows."""
    return f"{scene}{HOLDOUT_SUFFIX}"


def source_names(settings: CacheSettings, scenes: dict | None = None) -> tuple[list, list]:
    """(training names, validation names), sorted as a cache of ``settings``
    stores them, without building it; ``scenes``: :func:`training_scenes`.

    Raises:
        CacheError: see :func:`training_scenes` and :func:`validation_scenes`.
    """
    train = [p.name for p in (training_scenes(settings) if scenes is None else scenes)]
    train += [f"synthetic_{settings.synthetic_seed + i}" for i in range(settings.synthetic)]
    val = [holdout_name(name) for name in settings.holdout_scenes]
    val += ["synthetic_val" for name in settings.val_scenes if name == "synthetic"]
    val += [p.name for p in validation_scenes(settings)]
    return sorted(train), sorted(val)


FORMAT_VERSION = 3
"""The cache layout's version; a cache of another is refused."""


def _file_digest(paths) -> str:
    digest = hashlib.sha256()
    for path in sorted(paths):
        digest.update(str(Path(path).name).encode())
        digest.update(Path(path).read_bytes())
    return digest.hexdigest()


def fingerprint(settings: CacheSettings, scenes: dict | None = None) -> str:
    """SHA-256 of the settings and of every file a build reads;
    ``scenes``: :func:`training_scenes` of ``settings``, when the caller has it."""
    digest = hashlib.sha256(f"v{FORMAT_VERSION}".encode())
    digest.update(settings.to_json().encode())
    sources = list(training_scenes(settings) if scenes is None else scenes)
    sources += validation_scenes(settings)
    for name in settings.texture_scenes:
        try:
            sources.append(data_folder.find_scene(name, settings.data_dir))
        except (formats.LightFieldError, TypeError):
            pass
    for scene in sources:                 # the 17 cross views, the GT and the cfg, any naming
        try:
            files = lightfield.source_files(scene)
        except formats.LightFieldError as exc:
            raise CacheError(str(exc)) from None
        digest.update(_file_digest(files).encode())
    for labels in teacher.teacher_maps(settings).values():
        digest.update(labels.sha256.encode())
        if labels.mask is not None:
            digest.update(_file_digest([labels.mask]).encode())
    return digest.hexdigest()


def holdout_split(height: int, holdout_rows: int, margin: int, scene="scene"):
    """((lo, hi) training, (lo, hi) held-out) half-open centre rows of a scene
    whose bottom ``holdout_rows`` are held out, ``margin`` rows apart from the
    split on each side so that no patch of one part reads a row of the other.

    Raises:
        CacheError: either part would hold no patch centre.
    """
    split = height - holdout_rows
    train_rows, held_rows = (margin, split - margin), (split + margin, height - margin)
    if train_rows[1] <= train_rows[0] or held_rows[1] <= held_rows[0]:
        raise CacheError(f"{scene}: holdout_rows {holdout_rows} of {height} rows leaves no patch "
                         f"centre in the training or the held-out part (margin {margin})")
    return train_rows, held_rows


def expected_bytes(settings: CacheSettings, real: dict) -> int:
    """About how many bytes the cache of ``settings`` and training scenes ``real`` takes."""
    margin = settings.margin
    levels = max(settings.refocus, 1)

    def level(height, width):
        return 2 * 9 * (height + 2 * margin) * (width + 2 * margin) * 3 + 4 * height * width

    def size_of(folder):
        params = (formats.read_parameters(folder / CFG_FILE)
                  if (folder / CFG_FILE).is_file() else formats.SceneParameters())
        return (params.image_resolution_y_px or 512, params.image_resolution_x_px or 512)

    synthetic_size = tuple(settings.synthetic_size)
    total = sum(levels * level(*size_of(Path(scene))) for scene in real)
    total += settings.synthetic * levels * level(*synthetic_size)
    total += sum(level(*synthetic_size) for name in settings.val_scenes if name == "synthetic")
    total += sum(level(512, 512) for name in settings.val_scenes if name != "synthetic")
    total += sum(level(*size_of(Path(scene))) for scene in real
                 if Path(scene).name in settings.holdout_scenes)
    return int(total * 1.02) + 2**20                 # HDF5's chunk index and attributes
