"""A training run folder: ``config.json`` (the :class:`config.TrainConfig`, run
id, study), ``.lock``, ``log.csv`` (one row per epoch), ``progress.png``,
``best.keras``, ``last.keras`` and ``ckpt-<step>/`` (``model.keras`` with the
optimizer state, ``state.json``). A folder holding a run is never clobbered:
it is resumed or, on request, overwritten; only its own run's checkpoints are
pruned. Every file is written atomically but log.csv, which Keras appends to
and a resume truncates.

Keras is imported only by the functions that touch a model, so the CLIs can
read a run folder before they choose the backend.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
import shutil
from pathlib import Path

from .config import REMOVED_OPTIONS, TrainConfig, TrainConfigError
from .formats import write_atomic
from .errors import EpiOrmError

RUN_FILES = ("config.json", "log.csv", "progress.png", "best.keras", "last.keras")
"""The files of a run folder besides its checkpoints (the cache is not part of a run)."""

LOCK_FILE = ".lock"
"""The run folder's lock file (:mod:`epi_orm_keras.locks`): one train() per folder."""

KEEP_CHECKPOINTS = 2
"""Checkpoints kept per run: the newest and one to fall back on if it is damaged."""


_CKPT = re.compile(r"^ckpt-(\d+)$")


class RunFolderError(EpiOrmError, ValueError):
    """A run folder that cannot be started or resumed as asked; names the folder."""


class TrainingInterrupted(Exception):
    """Raised from a callback after SIGTERM/SIGINT, once the checkpoint is written."""


def learning_rate(model: keras.Model) -> float:
    """The compiled optimizer's current learning rate."""
    import keras

    return float(keras.ops.convert_to_numpy(model.optimizer.learning_rate))


def checkpoints_by_step(run_dir: Path) -> list:
    """``ckpt-<step>`` folders of a run folder, sorted by step number (oldest first)."""
    found = [(int(m.group(1)), p) for p in Path(run_dir).glob("ckpt-*")
             if p.is_dir() and (m := _CKPT.match(p.name))]
    return [p for _, p in sorted(found)]


def newest_step(run_dir: Path) -> int:
    """The step of the newest ``ckpt-<step>`` folder (0 without one)."""
    found = checkpoints_by_step(run_dir)
    return int(_CKPT.match(found[-1].name).group(1)) if found else 0


@dataclasses.dataclass
class RunState:
    """A run's progress, saved as every checkpoint's ``state.json``: the steps
    and epochs done, the current epoch's running loss, the best monitored
    score, the training seconds, the run's id and its lowest epoch loss."""

    step: int = 0
    epochs_done: int = 0
    epoch_loss_sum: float = 0.0
    epoch_loss_count: int = 0
    best: float | None = None
    elapsed: float = 0.0
    run_id: str | None = None
    lowest_loss: float | None = None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "RunState":
        """Inverse of :meth:`to_dict`; a key it lacks takes its default.

        Raises:
            TypeError: an unknown key.
            RunFolderError: the checkpoint holds an average of the weights
                (the removed ``--ema-momentum``).
        """
        values = dict(values)
        if values.pop("ema_in_model", False):
            raise RunFolderError(f"this checkpoint holds {REMOVED_OPTIONS['ema_momentum']}")
        state = cls(**values)
        state.step = int(state.step)
        return state


def read_checkpoint_state(ckpt: Path) -> RunState:
    """The run state of a checkpoint folder.

    Raises:
        RunFolderError: ``state.json`` or ``model.keras`` missing, or unreadable.
    """
    state_file, model_file = ckpt / "state.json", ckpt / "model.keras"
    if not state_file.is_file():
        raise RunFolderError(f"{ckpt.name}: no state.json")
    if not model_file.is_file():
        raise RunFolderError(f"{ckpt.name}: no model.keras")
    try:
        state = RunState.from_dict(json.loads(state_file.read_text()))
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise RunFolderError(f"{ckpt.name}: unreadable state.json ({exc})") from None
    return state


def run_contents(run_dir: Path) -> list:
    """Names of the run artefacts (:data:`RUN_FILES`, checkpoints) in a folder."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    names = [name for name in RUN_FILES if (run_dir / name).exists()]
    return names + [p.name for p in checkpoints_by_step(run_dir)]


def clear_run(run_dir: Path) -> list:
    """Delete a run's artefacts (not the patch cache); returns what was removed."""
    removed = run_contents(run_dir)
    for name in removed:
        target = Path(run_dir) / name
        if target.is_dir():
            shutil.rmtree(target)
        else:
            target.unlink()
    remove_stale_temps(run_dir)
    return removed


def remove_stale_temps(run_dir: Path) -> None:
    """Delete the temporary files and checkpoint folders a killed writer left
    in a run folder; called with the folder's lock held, so no live writer
    owns them."""
    for tmp in Path(run_dir).glob(".*.tmp"):
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)


def model_bytes(model: keras.Model, folder: Path) -> bytes:
    """``model`` as ``.keras`` bytes (with the optimizer state), saved through ``folder``."""
    import tempfile

    try:
        with tempfile.TemporaryDirectory(dir=folder, prefix=".model-", suffix=".tmp") as tmp:
            model.save(Path(tmp) / "model.keras")
            return (Path(tmp) / "model.keras").read_bytes()
    except OSError as exc:
        raise OSError(exc.errno, f"{folder}: cannot save the model there "
                                 f"({exc.strerror or exc})") from None


def save_checkpoint(run_dir: Path, model: keras.Model, state: RunState,
                    payload: bytes | None = None, keep: int = KEEP_CHECKPOINTS) -> Path:
    """Write the model (optimizer included) and run state as one checkpoint
    folder, atomically, then prune this run's checkpoints to the newest
    ``keep``; ``payload``: :func:`model_bytes` of ``model`` when already made.

    Raises:
        OSError: a write failed (naming the checkpoint folder).
    """
    final = run_dir / f"ckpt-{state.step:09d}"
    tmp = run_dir / f".ckpt-{state.step:09d}.tmp"
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        with open(tmp / "model.keras", "wb") as handle:
            handle.write(model_bytes(model, run_dir) if payload is None else payload)
            os.fsync(handle.fileno())
        (tmp / "state.json").write_text(json.dumps(state.to_dict(), indent=2))
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise OSError(exc.errno, f"{final}: cannot write the checkpoint ({exc.strerror or exc}); "
                                 "the earlier checkpoints are unchanged") from None
    own = []
    for ckpt in checkpoints_by_step(run_dir):
        try:
            other = read_checkpoint_state(ckpt)
        except RunFolderError:
            continue                     # damaged: kept for the user to inspect
        if other.run_id == state.run_id and other.step <= state.step:
            own.append(ckpt)
    for old in own[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def resume_point(run_dir: Path, log):
    """(path, state, model) of the run's newest checkpoint that loads, or None
    without a run.

    Raises:
        RunFolderError: the folder holds a run but no checkpoint of it loads.
    """
    import keras

    record = read_run_record(run_dir)
    run_id = record.run_id if record else None
    problems = []
    for ckpt in reversed(checkpoints_by_step(run_dir)):
        try:
            state = read_checkpoint_state(ckpt)
            if run_id is not None and state.run_id not in (None, run_id):
                raise RunFolderError(f"{ckpt.name}: belongs to run {state.run_id}, "
                                     f"not this folder's run {run_id}")
            model = keras.saving.load_model(ckpt / "model.keras", safe_mode=True)
        except Exception as exc:  # a damaged .keras raises zipfile, JSON or Keras errors alike
            reason = (str(exc) or type(exc).__name__).splitlines()[0][:300]
            problems.append(reason if reason.startswith(ckpt.name) else f"{ckpt.name}: {reason}")
            log(f"--resume: skipping {problems[-1]}")
            continue
        if problems:
            log(f"--resume: falling back to {ckpt.name} (step {state.step})")
        return ckpt, state, model
    if run_contents(run_dir):
        listed = "; ".join(problems) or "no checkpoint"
        raise RunFolderError(f"{run_dir}: --resume found no complete checkpoint ({listed}); "
                             "pass --overwrite to delete this run and start again")
    return None

def save_model_atomic(model: keras.Model, path: Path) -> None:
    """``model`` as a ``.keras`` file at ``path``, written atomically."""
    write_atomic(path, model_bytes(model, Path(path).parent))


def read_log(path: Path) -> list:
    """Rows of a log.csv (dicts of strings); a truncated last line is dropped."""
    if not Path(path).is_file():
        return []
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        return [row for row in reader
                if None not in row.values() and None not in row and row.get("epoch")]


def truncate_log(path: Path, epochs_done: int) -> None:
    """Keep the rows of the epochs a checkpoint has seen (no duplicates after a crash)."""
    path = Path(path)
    if not path.is_file():
        return
    with open(path, newline="") as handle:
        header = next(csv.reader(handle), None)
    rows = [r for r in read_log(path) if int(r["epoch"]) < epochs_done]
    if header is None:
        path.unlink()
        return
    lines = [",".join(header)] + [",".join(r[k] for k in header) for r in rows]
    write_atomic(path, ("\n".join(lines) + "\n").encode())


@dataclasses.dataclass(frozen=True)
class RunRecord:
    """A run folder's ``config.json``: the :class:`TrainConfig` it was last
    started with, the run's id, and the study that made it ("" and {} for
    the paper's recipe)."""

    config: TrainConfig
    run_id: str | None = None
    study: str = ""
    study_settings: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"run_id": self.run_id, **({"study": self.study} if self.study else {}),
                **({"study_settings": self.study_settings} if self.study_settings else {}),
                **self.config.to_dict()}


def read_run_record(run_dir) -> RunRecord | None:
    """The :class:`RunRecord` of a run folder (None: no config.json).

    Raises:
        TrainConfigError: a setting of config.json is invalid (named).
        RunFolderError: config.json unreadable or from an incompatible version.
    """
    saved = Path(run_dir) / "config.json"
    if not saved.is_file():
        return None
    try:
        values = json.loads(saved.read_text())
        settings = values.get("study_settings") or {}
        if not isinstance(settings, dict):
            raise TypeError(f"study_settings is a {type(settings).__name__}, not a mapping")
        return RunRecord(TrainConfig.from_dict(values), values.get("run_id"),
                         str(values.get("study") or ""), settings)
    except TrainConfigError as exc:
        raise TrainConfigError(f"{saved}: {exc}") from None
    except (ValueError, TypeError, AttributeError, UnicodeDecodeError) as exc:
        raise RunFolderError(f"{saved}: not a run config of this version ({exc}); pass "
                             "--overwrite to start a new run in this folder") from None


def read_run_config(run_dir) -> TrainConfig | None:
    """:func:`read_run_record`'s config (None: no config.json); same Raises."""
    record = read_run_record(run_dir)
    return None if record is None else record.config
