"""Argument and file checks for the studies' scripts, made before any work,
each failure one line naming the flag, the path and what to do (the CLIs'
standard). The core's CLIs have their own in train.py and evaluate.py."""

from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path

from epi_orm_keras.config import MAX_BATCH, VAL_BATCH
from epi_orm_keras.cli import error_exit


class ScriptError(ValueError):
    """Bad input to a study's script; printed as one line."""


def bounded(kind, low, high):
    """An argparse ``type`` that parses ``kind`` and refuses values outside
    ``low..high`` (argparse then names the flag in its one-line error)."""
    import argparse

    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a {kind.__name__}: {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be in {low}..{high}, got {text}")
        return value

    parse.__name__ = kind.__name__
    return parse


def data_folder(given):
    """The HCI dataset root (``--data-dir`` or ``$EPI_ORM_DATA``), which must exist."""
    from epi_orm_keras import formats, lightfield

    try:
        return lightfield.require_data_dir(given)
    except formats.LightFieldError as exc:
        raise ScriptError(str(exc)) from None


def model_files(paths, flag: str = "--weights") -> None:
    """Every weights argument resolves as ``epi_orm_keras.load`` resolves it:
    a bundled preset's name, a preset folder, a .keras or Keras-2 file (the
    content is loaded and checked by :func:`loaded_models`)."""
    from epi_orm_keras.presets import PresetError, preset_folder

    for path in paths:
        try:
            if preset_folder(path) is not None:
                continue
        except PresetError as exc:
            raise ScriptError(f"{flag} {exc}") from None
        if not Path(path).is_file():
            raise ScriptError(f"{flag} {path}: no such file or preset")


def loaded_models(paths, flag: str = "--weights") -> list:
    """``weights.load_model_file`` of each path, all before any is used."""
    from epi_orm_keras.weights import WeightsError, load_model_file

    model_files(paths, flag)
    loaded = []
    for path in paths:
        try:
            loaded.append(load_model_file(path))
        except WeightsError as exc:
            raise ScriptError(f"{flag}: {exc}") from None
    return loaded


def folders(paths, flag: str) -> None:
    for path in map(Path, paths):
        if not path.is_dir():
            raise ScriptError(f"{flag} {path}: folder not found")


def output_file(path, flag: str = "--out") -> Path:
    """A file path whose folder can be written (created if missing), not a folder."""
    from epi_orm_keras import formats

    path = Path(path)
    if path.is_dir():
        raise ScriptError(f"{flag} {path}: is a folder; give a file path")
    try:
        formats.check_output_dir(path.parent, f"{flag} {path}: its folder")
    except OSError as exc:
        raise ScriptError(formats.os_error_line(exc)) from None
    return path


def positive(value, flag: str) -> None:
    if value < 1:
        raise ScriptError(f"{flag} must be >= 1, got {value}")


@contextlib.contextmanager
def scratch_folder(given):
    """``given`` (created), or a temporary folder removed afterwards: scratch
    files go into the checkout only when asked."""
    if given is not None:
        Path(given).mkdir(parents=True, exist_ok=True)
        yield Path(given)
        return
    with tempfile.TemporaryDirectory(prefix="epi-orm-scratch-") as tmp:
        yield Path(tmp)


def add_pixel_set_arguments(parser) -> None:
    """The flags of the scripts that score weights on the validation pixel sets."""
    parser.add_argument("--data-dir", type=Path, default=None,
                        help="HCI root (default: $EPI_ORM_DATA)")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="keep the pixel-set cache here (default: a temporary folder)")
    add_precision_argument(parser)
    parser.add_argument("--batch-size", type=bounded(int, 1, MAX_BATCH), default=VAL_BATCH,
                        help=f"model batch (default: {VAL_BATCH})")


def add_precision_argument(parser, default: str = "auto") -> None:
    """``--precision`` with the core's choices (:data:`runtime.PRECISIONS`)."""
    from epi_orm_keras import runtime

    parser.add_argument("--precision", choices=runtime.PRECISIONS, default=default,
                        help=f"compute precision; auto: bf16 where the machine computes it "
                             f"natively (default: {default})")


def resolve_precision(value: str, log=print) -> str:
    """"fp32" or "bf16" for a ``--precision`` value, once the backend is chosen;
    an "auto" choice is said with its reason."""
    from epi_orm_keras import runtime

    chosen, reason = runtime.resolve_precision(value)
    if value == "auto":
        log(f"precision: {chosen} ({reason})")
    return chosen


def run(main_body) -> int:
    """Run ``main_body()``; a :class:`ScriptError` or OSError becomes one line and exit 2."""
    from epi_orm_keras import formats

    from epi_orm_keras.weights import WeightsError

    try:
        return main_body()
    except (ScriptError, formats.LightFieldError, WeightsError) as exc:
        return error_exit(exc)
    except OSError as exc:
        return error_exit(formats.os_error_line(exc))
