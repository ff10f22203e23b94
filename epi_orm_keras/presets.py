"""Presets: a model by name, in keras-hub's folder shape.

A preset folder holds ``config.json`` (the model, serialised by Keras),
``model.weights.h5`` (its weights) and ``metadata.json`` (what it was trained
on, how, and its scores). The bundled preset ships inside the package.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import shutil
import tempfile
import zipfile
from pathlib import Path
from .errors import EpiOrmError

PRESET_DIR = Path(__file__).resolve().parent / "presets"
BUNDLED_PRESET = "epi_orm_hci"
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.weights.h5"
METADATA_FILE = "metadata.json"


class PresetError(EpiOrmError, ValueError):
    """A preset name that does not exist, or a folder that is not a preset."""


def preset_names() -> list[str]:
    """The names of the bundled presets."""
    return sorted(p.name for p in PRESET_DIR.iterdir() if (p / CONFIG_FILE).is_file())


def is_explicit_path(name_or_path) -> bool:
    """Whether ``name_or_path`` is written as a path (a separator, ``.``, ``~``
    or absolute) rather than a bare name that may be a bundled preset's."""
    text = str(name_or_path)
    return os.sep in text or "/" in text or text.startswith((".", "~"))


def preset_folder(name_or_path) -> Path | None:
    """The folder of a preset: a bundled preset's name means the bundled
    preset, whatever the working directory holds (``./name`` is the folder);
    any other existing folder must be a preset. None: not a preset.

    Raises:
        PresetError: a folder without ``config.json`` and ``model.weights.h5``.
    """
    if not is_explicit_path(name_or_path) and str(name_or_path) in preset_names():
        return PRESET_DIR / str(name_or_path)
    path = Path(name_or_path).expanduser()
    if path.is_dir():
        missing = [f for f in (CONFIG_FILE, WEIGHTS_FILE) if not (path / f).is_file()]
        if missing:
            raise PresetError(f"{path}: not a preset folder (no {' or '.join(missing)})")
        return path
    return None


def describe(name_or_path) -> str:
    """Where a weights argument comes from, for the outputs' labels."""
    folder = preset_folder(name_or_path)
    if folder is not None and folder.parent == PRESET_DIR:
        return f"bundled preset {folder.name}"
    return f"preset folder {folder.resolve()}" if folder is not None else str(
        Path(name_or_path).expanduser().resolve())


def verify_weights(folder) -> None:
    """Check a preset's weights against the ``weights_sha256`` its metadata
    records (a preset without one is not checked).

    Raises:
        PresetError: the weights' bytes differ from what was recorded.
    """
    folder = Path(folder)
    meta = folder / METADATA_FILE
    try:
        recorded = json.loads(meta.read_text(encoding="utf-8")).get("weights_sha256") \
            if meta.is_file() else None
    except (OSError, ValueError) as exc:
        raise PresetError(f"{meta}: unreadable metadata ({exc})") from None
    if not recorded:
        return
    digest = hashlib.sha256()
    with open(folder / WEIGHTS_FILE, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    if digest.hexdigest() != recorded:
        raise PresetError(f"{folder / WEIGHTS_FILE}: its SHA-256 {digest.hexdigest()[:12]}... "
                          f"is not the {recorded[:12]}... that {METADATA_FILE} records: the "
                          "weights were changed or damaged; reinstall or re-save the preset")


def find_preset(name_or_path) -> Path:
    """:func:`preset_folder`, which must find one.

    Raises:
        PresetError: neither a bundled preset's name nor a preset folder.
    """
    folder = preset_folder(name_or_path)
    if folder is None:
        raise PresetError(f"{name_or_path}: no such preset (bundled: {', '.join(preset_names())})")
    return folder


def read_metadata(name_or_path) -> dict:
    """A preset's ``metadata.json`` ({} when the folder has none).

    Raises:
        PresetError: not a preset name or folder.
    """
    path = find_preset(name_or_path) / METADATA_FILE
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}


def load_preset(folder, cls=None):
    """The ``cls`` model of a preset folder, with its weights.

    Raises:
        PresetError: the weights differ from the checksum the metadata
            records, the config is not a ``cls``, or the weights do not fit it.
    """
    import keras

    folder = Path(folder)
    verify_weights(folder)
    try:
        config = json.loads((folder / CONFIG_FILE).read_text(encoding="utf-8"))
        model = keras.saving.deserialize_keras_object(config)
    except Exception as exc:
        raise PresetError(f"{folder / CONFIG_FILE}: cannot build the model: {exc}") from None
    if cls is not None and not isinstance(model, cls):
        raise PresetError(f"{folder / CONFIG_FILE}: holds a {type(model).__name__}, "
                          f"not an EPI-ORM model ({cls.__name__})")
    try:
        model.load_weights(folder / WEIGHTS_FILE)
    except Exception as exc:
        raise PresetError(f"{folder / WEIGHTS_FILE}: does not fit the model in "
                          f"{CONFIG_FILE}: {exc}") from None
    return model


def save_preset(model, folder, metadata: dict | None = None) -> Path:
    """Write ``model`` as the new preset ``folder`` (all three files or none),
    ``metadata`` stored beside the versions and date; returns ``folder``.

    Raises:
        FileExistsError: ``folder`` exists and is not empty.
    """
    import keras

    from epi_orm_keras import __version__

    folder = Path(folder)
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise FileExistsError(f"{folder}: exists and is not an empty folder; a preset is "
                              "never written over another")
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        config = keras.saving.serialize_keras_object(model)
        (tmp / CONFIG_FILE).write_text(json.dumps(config, indent=2) + "\n", encoding="utf-8")
        # Keras' .keras writer keeps HDF5 in memory (a save_weights onto a full
        # disk crashes in HDF5); its weights file is a .weights.h5 as save_weights writes.
        from .formats import write_atomic

        with tempfile.TemporaryDirectory(dir=tmp, prefix=".model-") as work:
            model.save(Path(work) / "model.keras")
            with zipfile.ZipFile(Path(work) / "model.keras") as archive:
                weights = archive.read(WEIGHTS_FILE)
        write_atomic(tmp / WEIGHTS_FILE, weights)
        facts = {"keras_version": keras.__version__, "epi_orm_keras_version": __version__,
                 "date_saved": datetime.date.today().isoformat(), **(metadata or {}),
                 "weights_sha256": hashlib.sha256((tmp / WEIGHTS_FILE).read_bytes()).hexdigest()}
        (tmp / METADATA_FILE).write_text(json.dumps(facts, indent=2) + "\n", encoding="utf-8")
        if folder.exists():
            folder.rmdir()
        os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def weights_file(name_or_path) -> Path:
    """The file whose bytes hold the weights: a preset's ``model.weights.h5``,
    else the path itself (what a record's checksum is taken of)."""
    try:
        folder = preset_folder(name_or_path)
    except PresetError:
        folder = None
    return folder / WEIGHTS_FILE if folder is not None else Path(name_or_path)
