"""An evaluation's output folder: what ``epi-orm-evaluate`` may write, lock and empty.

The folder carries :data:`MARKER`, a JSON list of every file the evaluations
in it wrote (relative paths), and :data:`LOCK_FILE` (:mod:`locks`) while one
runs. ``--overwrite`` removes only the files the marker lists, and only when
the folder holds nothing else; a folder without the marker is never emptied.
An ``--out`` that is, or holds, an input of the run (a light field, weights,
a preset, the data folder), the working directory, a repository root, a home
folder or ``/`` is refused, symlinks resolved first.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path

from . import locks
from .formats import check_output_dir, write_atomic
from .errors import EpiOrmError

MARKER = ".epi-orm-evaluation.json"
"""The marker of a folder evaluate wrote, listing its files."""

LOCK_FILE = ".lock"
"""The lock of the evaluation writing the folder: one writer at a time."""

_OWN = {MARKER, LOCK_FILE}


class OutputFolderError(EpiOrmError, OSError):
    """An ``--out`` that evaluate must not write or empty; names the folder and why."""


def _listing(folder: Path, limit: int = 5) -> str:
    names = _files(folder)
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def _files(folder: Path) -> list[str]:
    """Every file and link under ``folder`` (relative, as str), the marker and lock aside."""
    found = []
    for root, dirs, files in os.walk(folder, followlinks=False):
        rel = Path(root).relative_to(folder)
        for name in files + [d for d in dirs if (Path(root) / d).is_symlink()]:
            path = str(rel / name) if str(rel) != "." else name
            if path not in _OWN:
                found.append(path)
    return sorted(found)


def written_files(folder) -> list[str]:
    """The files :data:`MARKER` lists (relative), [] without one.

    Raises:
        OutputFolderError: a marker that cannot be read.
    """
    marker = Path(folder) / MARKER
    if not marker.is_file():
        return []
    try:
        listed = json.loads(marker.read_text())["files"]
        return [str(p) for p in listed]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise OutputFolderError(f"{marker}: unreadable evaluation marker ({exc}); the folder is "
                                "left as it is: choose another --out") from None


def is_evaluation(folder) -> bool:
    """Whether ``folder`` carries the marker of an evaluation."""
    return (Path(folder) / MARKER).is_file()


def record(folder) -> None:
    """Add every file now under ``folder`` to its marker (the lock is held:
    what is there was written by this evaluation or listed before)."""
    folder = Path(folder)
    write_atomic(folder / MARKER, json.dumps({"files": _files(folder)}, indent=1).encode())


def _protected(out: Path, inputs) -> str | None:
    """Why ``out`` (resolved) must not be written or emptied, or None."""
    if out == Path(out.anchor):
        return "is the file system's root"
    if out == Path.cwd().resolve():
        return "is the current directory"
    if out == Path.home().resolve() or out.parent == Path("/home"):
        return "is a home folder"
    if (out / ".git").exists():
        return "is a repository root"
    for given in inputs:
        path = Path(given).expanduser().resolve()
        if path == out:
            return f"is an input of this evaluation ({given})"
        if out in path.parents:
            return f"holds an input of this evaluation ({given})"
    return None


def check_out(out, inputs=()) -> Path:
    """``out`` resolved, or the reason it may not be written.

    Raises:
        OutputFolderError: see :func:`_protected`.
    """
    resolved = Path(out).expanduser().resolve()
    why = _protected(resolved, inputs)
    if why is not None:
        shown = f"{out}" + (f" ({resolved})" if str(resolved) != str(out) else "")
        raise OutputFolderError(f"--out {shown} {why}: evaluate writes and empties only a folder "
                                "of its own; choose a new --out")
    return resolved


def free_default(out) -> Path:
    """``out``, or when it holds anything the first free ``<out>_2``, ``<out>_3``, ..."""
    out = Path(out)
    if not (out.is_dir() and any(out.iterdir())):
        return out
    number = 2
    while (out.parent / f"{out.name}_{number}").exists():
        number += 1
    return out.parent / f"{out.name}_{number}"


def _empty(folder: Path, log) -> None:
    """Remove the files the marker lists, then the folders they leave empty."""
    listed = written_files(folder)
    log(f"--overwrite: removing the {len(listed)} files an earlier evaluation wrote in {folder}")
    for rel in listed:
        (folder / rel).unlink(missing_ok=True)
    for root, dirs, _ in sorted(os.walk(folder), key=lambda w: -len(w[0])):
        if Path(root) != folder and not os.listdir(root):
            os.rmdir(root)
    write_atomic(folder / MARKER, json.dumps({"files": []}).encode())


@contextlib.contextmanager
def claim(out, overwrite: bool = False, inputs=(), log=print):
    """Hold ``out`` for one evaluation: checked, locked, marked, and under
    ``overwrite`` emptied of an earlier evaluation's files; at the end (however
    it ends) the marker lists what was written, and a folder this call created
    and nothing was written to is removed.

    Args:
        out: the output folder (created if missing).
        overwrite: empty an earlier evaluation's files first.
        inputs: paths this evaluation reads (light fields, weights, the data folder).
        log: where the emptying is reported.

    Yields:
        The folder, resolved.

    Raises:
        OutputFolderError: see :func:`check_out`; a folder holding files
            evaluate did not write (named), or an earlier evaluation without
            ``overwrite``.
        locks.LockError: another evaluation writes it.
        OSError: it cannot be created or written.
    """
    given = out
    out = check_out(out, inputs)
    if out.exists() and not out.is_dir():
        raise OutputFolderError(f"--out {given}: exists and is not a folder")
    created = not out.exists()
    if not created and not is_evaluation(out) and _files(out):
        raise OutputFolderError(f"--out {given}: holds files evaluate did not write "
                                f"({_listing(out)}); it is never emptied, --overwrite or not: "
                                "choose a new or empty --out")
    check_output_dir(out, "--out")
    try:
        with locks.exclusive(out / LOCK_FILE, f"--out {given}", log):
            listed = set(written_files(out))
            foreign = [p for p in _files(out) if p not in listed]
            if foreign:
                raise OutputFolderError(f"--out {given}: holds files evaluate did not write "
                                        f"({', '.join(foreign[:5])}); it is never emptied: "
                                        "remove them or choose another --out")
            if listed and not overwrite:
                raise OutputFolderError(f"--out {given}: holds an earlier evaluation "
                                        f"({_listing(out)}); --overwrite removes only its files, "
                                        "or choose another --out")
            if listed:
                _empty(out, log)
            record(out)
            try:
                yield out
            finally:
                record(out)
    finally:
        if created and not _files(out):
            shutil.rmtree(out, ignore_errors=True)
