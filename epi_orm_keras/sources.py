"""Where a patch cache's data come from: the training, validation, texture,
self-supervised and pseudo-labelled sources of :class:`config.CacheSettings`,
the guards on them (no held-out benchmark scene, no name taken twice), and
the fingerprint of their files. The h5 format is :mod:`epi_orm_keras.cache`'s.
"""

from __future__ import annotations

import warnings
from pathlib import Path

from . import hci, lightfield, pseudo_gt
from .config import CacheSettings
from .hci import GT_FILE, TRAINING_SCENES


class CacheError(ValueError):
    """A missing, stale, truncated or corrupt cache; the message names the file."""


def training_scene_paths(settings: CacheSettings, warn: bool = False) -> list:
    """Training scenes with GT: ``additional/*`` folders that have one, then
    the scene folders of each of ``settings.render_dirs``.

    With ``warn`` (the cache build: once per build, and only when a cache is
    built), warns how many of the benchmark's training scenes are absent or lack GT.

    Raises:
        CacheError: a test scene among them; a render folder missing or
            holding no scene with GT.
    """
    scenes = _additional_scenes(settings, warn) + rendered_scenes(settings)
    seen = {}
    for scene in scenes:
        if scene.name in seen:
            raise CacheError(f"training scene name {scene.name!r} is taken twice: {seen[scene.name]} "
                             f"and {scene}; each scene is stored under its name, rename one")
        seen[scene.name] = scene
    return scenes


def rendered_scenes(settings: CacheSettings) -> list:
    """The scene folders (with GT) of ``settings.render_dirs``; test scenes refused.

    Raises:
        CacheError: a folder that is missing or holds no scene with GT.
    """
    found = []
    for folder in map(Path, settings.render_dirs):
        if not folder.is_dir():
            raise CacheError(f"--render-dirs {folder}: folder not found")
        scenes = [p for p in sorted(folder.iterdir())
                  if p.is_dir() and not p.name.startswith(".") and (p / GT_FILE).is_file()]
        if not scenes:
            raise CacheError(f"--render-dirs {folder}: no scene folder with {GT_FILE} in it")
        for scene in scenes:
            check_source(scene.name, "rendered training scene", scene)
        found += scenes
    return found


def _additional_scenes(settings: CacheSettings, warn: bool = False) -> list:
    if not settings.data_dir:
        return []
    root = Path(settings.data_dir) / "additional"
    found = []
    if root.is_dir():
        for scene in sorted(root.iterdir()):
            if (scene / GT_FILE).is_file():
                check_source(scene.name, "training scene", scene)
                found.append(scene)
    missing = [name for name in TRAINING_SCENES if name not in {p.name for p in found}]
    if missing and warn:
        have = ", ".join(p.name for p in found) or "none"
        warnings.warn(f"training scenes without GT or not found under {root}: {len(missing)} of "
                      f"the paper's {len(TRAINING_SCENES)} (with GT: {have})", stacklevel=3)
    return found


def texture_images(settings: CacheSettings) -> list:
    textures = []
    for name in settings.texture_scenes:
        check_source(name, "texture scene")
        if settings.data_dir is None:
            continue
        try:
            lf = lightfield.read_light_field(lightfield.find_scene(name, settings.data_dir), views=[(4, 4)],
                                     load_gt=False)
        except lightfield.LightFieldError:
            continue
        textures.append(lf.centre)
    return textures


def check_source(name: str, role: str, path=None) -> None:
    """:func:`hci.check_source_scene` as a :class:`CacheError`."""
    try:
        hci.check_source_scene(name, role, path)
    except hci.HeldOutSceneError as exc:
        raise CacheError(str(exc)) from None


def source_names(settings: CacheSettings) -> tuple[list, list]:
    """The training and validation source names a cache of ``settings`` holds,
    in its order, found without building it (so that flags naming them are
    checked before the build); also refuses a test scene as a validation
    source.

    Returns:
        (training names, validation names), each sorted as the cache stores them.

    Raises:
        CacheError: a validation scene that is a test scene or is not found.
    """
    train = [p.name for p in training_scene_paths(settings)]
    train += [p.name for p in pseudo_label_scenes(settings)]
    train += list(settings.selfsup_scenes)
    train += [f"synthetic_{settings.synthetic_seed + i}" for i in range(settings.synthetic)]
    val = [f"{name}_holdout" for name in settings.holdout_scenes]
    for name in settings.val_scenes:
        if name == "synthetic":
            val.append("synthetic_val")
            continue
        check_source(name.split("/")[-1], "validation scene")
        if settings.data_dir is None:
            raise CacheError(f"validation scene {name!r} needs a dataset folder (data_dir)")
        try:
            val.append(lightfield.find_scene(name, settings.data_dir).name)
        except lightfield.LightFieldError as exc:
            raise CacheError(f"validation scene: {exc}") from None
    return sorted(train), sorted(val)


def pseudo_label_scenes(settings: CacheSettings) -> list:
    """The pseudo-labelled scene folders of ``settings.pseudo_label_dirs``.

    Raises:
        CacheError: a folder missing or without scenes, a record that cannot
            be read, a test scene as the source, or a scene name that is also
            another training scene's (both folders named).
    """
    found = []
    try:
        for root in settings.pseudo_label_dirs:
            for folder in pseudo_gt.pseudo_scene_folders(root):
                record = pseudo_gt.read_record(folder)
                check_source(Path(record["source"]).name, "pseudo-label source", record["source"])
                found.append(folder)
    except pseudo_gt.PseudoLabelError as exc:
        raise CacheError(f"--pseudo-label-dirs: {exc}") from None
    if found:
        taken = {p.name: p for p in training_scene_paths(settings)}
        for folder in found:
            other = taken.get(folder.name)
            if other is not None:
                raise CacheError(f"training scene name {folder.name!r} is taken twice: {other} "
                                 f"and the pseudo-labelled {folder}")
            taken[folder.name] = folder
    return found


def selfsup_scene(name: str, settings: CacheSettings) -> Path:
    """The folder of a self-supervised source; test scenes are refused."""
    check_source(name, "self-supervised scene")
    if settings.data_dir is None:
        raise CacheError(f"self-supervised scene {name!r} needs a dataset folder (data_dir)")
    return lightfield.find_scene(name, settings.data_dir)
