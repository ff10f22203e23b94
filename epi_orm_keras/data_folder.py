"""Finding the HCI dataset folder and its scenes by name (``--data-dir``,
``$EPI_ORM_DATA``, ``--scene``)."""

from __future__ import annotations

import os
from pathlib import Path

from .formats import LightFieldError
from .hci import BENCHMARK_SCENES, BENCHMARK_URL
from .lightfield import LightField, has_hci_views, read_light_field

DATA_ENV = "EPI_ORM_DATA"
"""Environment variable naming the HCI dataset root."""


def _data_dir_candidates() -> tuple[Path, ...]:
    return (Path("hci_dataset"), Path("..") / "shared" / "hci_dataset",
            Path(__file__).resolve().parents[2] / "shared" / "hci_dataset")


def default_data_dir() -> Path | None:
    """The HCI dataset root: ``$EPI_ORM_DATA``, else ``./hci_dataset`` or a
    ``shared/hci_dataset`` folder beside the checkout when they exist, else None."""
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env)
    return next((c for c in _data_dir_candidates() if c.is_dir()), None)


def data_dir_hint() -> str:
    """What to set when no dataset folder is found, and where it was looked for."""
    looked = ", ".join(str(c) for c in dict.fromkeys(_data_dir_candidates()))
    return (f"pass --data-dir or export {DATA_ENV}=<folder holding training/, additional/, "
            f"stratified/>; {DATA_ENV} is not set and none of {looked} exists")


def resolve_data_dir(data_dir=None) -> Path | None:
    """The dataset root to use: the one named (:func:`given_data_dir`, checked),
    else the one found (:func:`default_data_dir`), else None."""
    return given_data_dir(data_dir) or default_data_dir()


def require_data_dir(data_dir=None) -> Path:
    """:func:`resolve_data_dir`, raising LightFieldError when none is named or found."""
    found = resolve_data_dir(data_dir)
    if found is None:
        raise LightFieldError(f"no dataset folder: {data_dir_hint()}")
    return found


def given_data_dir(data_dir=None) -> Path | None:
    """``data_dir`` (``--data-dir``), else ``$EPI_ORM_DATA``, else None.

    Raises:
        LightFieldError: the named folder does not exist (naming the setting).
    """
    env = os.environ.get(DATA_ENV)
    given = Path(data_dir) if data_dir else (Path(env) if env else None)
    if given is not None and not given.is_dir():
        source = "--data-dir" if data_dir else f"${DATA_ENV}"
        raise LightFieldError(f"{source} {given}: dataset folder not found")
    return given


def list_scenes(data_dir) -> dict:
    """``{name: folder}`` of the scenes (folders with views) one level under each category."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise LightFieldError(f"{data_dir}: dataset folder not found")
    scenes = {}
    for folder in sorted(data_dir.iterdir()):
        candidates = [folder] + (sorted(folder.iterdir()) if folder.is_dir() else [])
        for scene in candidates:
            if scene.is_dir() and has_hci_views(scene):
                scenes.setdefault(scene.name, scene)
    return scenes


def find_scene(name: str, data_dir) -> Path:
    """The folder of scene ``name`` or ``category/name`` under ``root``.

    Raises:
        LightFieldError: no such scene (naming where a benchmark scene belongs,
            or listing the scenes found).
    """
    data_dir = Path(data_dir)
    direct = data_dir / name
    if direct.is_dir() and has_hci_views(direct):
        return direct
    scenes = list_scenes(data_dir)
    if name in scenes:
        return scenes[name]
    base = name.split("/")[-1]
    if "/" in name and base in scenes:
        raise LightFieldError(f"scene {name!r}: {direct} does not exist; scene {base!r} is at "
                              f"{scenes[base]} (pass --scene {base})")
    listed = ", ".join(sorted(scenes)) or "none"
    category = next((cat for cat, names in BENCHMARK_SCENES.items()
                     if name.split("/")[-1] in names), None)
    if category is not None:
        expected = data_dir / category / name.split("/")[-1]
        state = ("has no input_CamNNN.png views" if expected.is_dir() else "does not exist")
        raise LightFieldError(
            f"scene {name!r} is an HCI benchmark {category} scene that this data folder lacks: "
            f"expected at {expected} ({state}). Download the benchmark from {BENCHMARK_URL} "
            f"and unpack it so that {data_dir} holds {'/, '.join(BENCHMARK_SCENES)}/; "
            f"scenes found under {data_dir}: {listed}")
    raise LightFieldError(f"unknown scene {name!r} under {data_dir}; scenes found: {listed}")


def load_scene(name: str, data_dir, views="cross") -> LightField:
    """:func:`find_scene` then :func:`read_light_field`."""
    return read_light_field(find_scene(name, data_dir), views=views)
