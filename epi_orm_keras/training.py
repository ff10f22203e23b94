"""The paper's training recipe through ``model.fit`` (the authors' training
script; paper Sec. 4.1).

RMSprop (lr 1e-4), MAE loss, batch 128, 5,000 steps per epoch, a fresh random
batch per step from the offline cache (:mod:`epi_orm_keras.cache`,
:class:`sampling.PatchDataset`), validation after every epoch (BadPix
0.07/0.03/0.01, MSE*100, MAE on a fixed set of validation pixels), the
best-by-BadPix-0.07 model kept. One deviation: before each validation the BN
statistics are recomputed over ``bn_batches`` training batches with the weights
fixed (:class:`PreciseBatchNorm`; 0 keeps the original's moving averages).

The loop is Keras' own: :func:`train` builds the callbacks below and calls
``model.fit``; a caller adds its own ``keras.callbacks.Callback`` objects
(TensorBoard, ...) through ``train(..., callbacks=[...])``. They see the
validation figures as ``val_*`` in the epoch logs.

A run folder holds: ``config.json`` (the resolved :class:`TrainConfig` and the
run's id), ``log.csv`` (``keras.callbacks.CSVLogger``: one row per epoch,
Keras' 0-based epoch index), ``progress.png``, ``best.keras`` (best validation
BadPix 0.07), ``last.keras`` and ``ckpt-<step>/`` (``model.keras`` with the
optimizer state, ``state.json`` with step, epoch, best score, run id and the
running loss of a partial epoch), written every ``checkpoint_every`` steps,
at every epoch end and when SIGTERM/SIGINT stops the run.

A run folder is never clobbered: starting in a folder that holds a run needs
``resume=True`` (continue it) or ``overwrite=True`` (delete it first);
resuming takes the newest complete checkpoint of the folder's run, falling
back to older ones; only that run's checkpoints are pruned, by step number.
Every file is written to a temporary name and renamed into place, except
log.csv, which Keras appends to and a resume truncates to the checkpoint.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
import re
import shutil
import signal
import time
import uuid
from pathlib import Path

import keras
import numpy as np

from . import cache as cache_lib
from . import hci, locks, metrics, runtime
from .augment import AugmentSettings
from .cache import CacheSettings
from .config import ModelConfig, TrainConfig, TrainConfigError
from .lightfield import write_atomic
from .locks import LockError
from .losses import SupervisedAndPhotometric
from .model import build_model, config_from_model, recompute_batch_norm
from .sampling import (BN_STREAM, TRAIN_STREAM, PatchDataset, parse_scene_shares,
                       scene_probabilities)

RUN_FILES = ("config.json", "log.csv", "progress.png", "best.keras", "last.keras")
"""The files of a run folder besides its checkpoints (the cache is not part of a run)."""

LOCK_FILE = ".lock"
"""The run folder's lock file (:mod:`epi_orm_keras.locks`): one train() per folder."""

DIVERGENCE_FACTOR = 10.0
"""A running epoch loss above this multiple of the run's lowest epoch loss is
divergence: the run stops without saving, so the last good checkpoints stay."""

KEEP_CHECKPOINTS = 2
"""Checkpoints kept per run: the newest and one to fall back on if it is damaged."""

METRIC_KEYS = ("mae", "badpix_0.07", "badpix_0.03", "badpix_0.01", "mse_x100")
"""The validation metrics of the epoch logs."""

VAL_KEYS = tuple(f"val_{key}" for key in METRIC_KEYS)
"""What :class:`HCIValidation` adds to the epoch logs (and so to log.csv)."""


_CKPT = re.compile(r"^ckpt-(\d+)$")


class RunFolderError(ValueError):
    """A run folder that cannot be started or resumed as asked; names the folder."""


class TrainingInterrupted(Exception):
    """Raised from a callback after SIGTERM/SIGINT, once the checkpoint is written."""


def read_run_config(run_dir) -> TrainConfig | None:
    """The :class:`TrainConfig` a run folder was last started with (None: no config.json).

    Raises:
        RunFolderError: config.json unreadable or from an incompatible version.
    """
    saved = Path(run_dir) / "config.json"
    if not saved.is_file():
        return None
    try:
        return TrainConfig.from_dict(json.loads(saved.read_text()))
    except TrainConfigError as exc:
        raise TrainConfigError(f"{saved}: {exc}") from None
    except (ValueError, TypeError, AttributeError, UnicodeDecodeError) as exc:
        raise RunFolderError(f"{saved}: not a run config of this version ({exc}); pass "
                             "--overwrite to start a new run in this folder") from None


def _strategy_scope(cfg: TrainConfig):
    """Context in which to build the model: MirroredStrategy (TensorFlow) or a
    DataParallel distribution (JAX) with --distribute, else a no-op."""
    import contextlib

    if not cfg.distribute:
        return contextlib.nullcontext()
    backend = keras.backend.backend()
    if backend == "tensorflow":
        import tensorflow as tf

        gpus = tf.config.list_logical_devices("GPU")
        devices = [d.name for d in (gpus or tf.config.list_logical_devices("CPU"))]
        print(f"distribute: MirroredStrategy over {len(devices)} devices")
        return tf.distribute.MirroredStrategy(devices=devices).scope()
    if backend == "jax":
        distribution = keras.distribution.DataParallel()
        keras.distribution.set_distribution(distribution)
        print(f"distribute: DataParallel over {len(distribution.device_mesh.devices.reshape(-1))} "
              "devices")
        return contextlib.nullcontext()
    raise SystemExit(f"--distribute supports the tensorflow and jax backends, not {backend}")


@keras.saving.register_keras_serializable(package="epi_orm")
class WarmupCosine(keras.optimizers.schedules.LearningRateSchedule):
    """Linear warm-up from 0 to ``peak`` over ``warmup`` steps, then a cosine
    decay from ``peak`` to ``final`` at step ``total``, constant after it.

    A deviation from the paper's constant rate (Sec. 4.1), for fine-tuning:
    the warm-up keeps a fresh RMSprop (whose first updates are ~3x the rate
    in size, its accumulator starting at zero) from jolting trained weights,
    and the decay anneals at the end of a run of known length.

    Args:
        peak, final: learning rates (float).
        warmup, total: step counts (int), ``0 <= warmup < total``; the step is
            the optimizer's iteration count, which a resumed run restores.
    """

    def __init__(self, peak: float, final: float, warmup: int, total: int):
        if not 0 <= warmup < total:
            raise ValueError(f"WarmupCosine needs 0 <= warmup < total, got warmup={warmup}, "
                             f"total={total}")
        self.peak, self.final, self.warmup, self.total = float(peak), float(final), int(warmup), int(total)

    def __call__(self, step):
        step = keras.ops.cast(step, "float32")
        warm = self.peak * (step + 1.0) / max(self.warmup, 1)
        t = keras.ops.clip((step - self.warmup) / (self.total - self.warmup), 0.0, 1.0)
        decay = self.final + 0.5 * (self.peak - self.final) * (1.0 + keras.ops.cos(math.pi * t))
        return keras.ops.where(step < self.warmup, warm, decay)

    def get_config(self) -> dict:
        return {"peak": self.peak, "final": self.final, "warmup": self.warmup, "total": self.total}


def learning_rate_of(cfg: "TrainConfig"):
    """The optimizer's ``learning_rate`` for ``cfg``: a float (constant) or a
    :class:`WarmupCosine` over the run's ``cfg.steps``."""
    if cfg.lr_schedule == "constant":
        return cfg.lr
    if cfg.lr_warmup >= cfg.steps:
        raise TrainConfigError(f"TrainConfig.lr_warmup ({cfg.lr_warmup}) must be below the run's "
                               f"steps ({cfg.steps})")
    return WarmupCosine(cfg.lr, cfg.lr_final, cfg.lr_warmup, cfg.steps)


def compile_model(model: keras.Model, lr, photometric_weight: float | None = None,
                  ema_momentum: float = 0.0) -> None:
    """RMSprop(lr) with the MAE loss, as the original; with ``photometric_weight``
    the MAE where there is GT plus that weight times the photometric loss where
    there is none (:class:`losses.SupervisedAndPhotometric`).

    Args:
        lr: a float or a ``keras.optimizers.schedules.LearningRateSchedule``.
        ema_momentum: > 0: the optimizer keeps an exponential moving average
            of the weights (Keras' ``use_ema``), which
            ``keras.callbacks.SwapEMAWeights`` puts in the model for
            validation and saving.
    """
    loss = "mae"
    if photometric_weight is not None:
        cfg = config_from_model(model)
        loss = SupervisedAndPhotometric((cfg.n_views, cfg.patch_width, cfg.channels),
                                        photometric_weight)
    ema = {"use_ema": True, "ema_momentum": ema_momentum} if ema_momentum else {}
    model.compile(optimizer=keras.optimizers.RMSprop(learning_rate=lr, **ema), loss=loss)
    # Create RMSprop's accumulators now: created inside the first traced step,
    # they make TensorFlow trace the training step a second time (seconds per run).
    model.optimizer.build(model.trainable_variables)


def learning_rate(model: keras.Model) -> float:
    """The compiled optimizer's current learning rate."""
    return float(keras.ops.convert_to_numpy(model.optimizer.learning_rate))

def validation_pixels(val_sources: list, n_pixels: int, border: int, seed: int):
    """Fixed validation pixels: per validation scene, ``n_pixels`` (or all)
    centres drawn once from the HCI evaluation region (border excluded), within
    the source's ``centre_rows`` (a held-out region) and where the label is finite.

    Returns:
        [(source, ys, xs)] with int arrays (pixels,), one entry per scene.
    """
    rng = np.random.default_rng(seed + 7919)
    picks = []
    for levels in val_sources:
        source = levels[0]
        height, width = source.stacks.shape
        low, high = source.centre_rows or (0, height)
        ys, xs = np.mgrid[max(border, low):min(height - border, high), border:width - border]
        ys, xs = ys.ravel(), xs.ravel()
        finite = np.isfinite(source.label[ys, xs])
        ys, xs = ys[finite], xs[finite]
        if n_pixels and n_pixels < ys.size:
            sel = rng.choice(ys.size, n_pixels, replace=False)
            ys, xs = ys[sel], xs[sel]
        picks.append((source, ys, xs))
    return picks


def precise_batch_norm(model: keras.Model, train_sources: list, n_batches: int, batch_size: int,
                       seed: int, first_step: int = 0, probabilities=None) -> int:
    """Recompute the BN statistics over ``n_batches`` training batches of
    ``batch_size`` (:func:`model.recompute_batch_norm`): batches ``first_step``
    .. ``first_step + n_batches - 1`` of the BN stream (:data:`sampling.BN_STREAM`),
    apart from the training stream, which is the same with or without them;
    ``probabilities``: the training stream's scene probabilities, so that the
    statistics are those of the batches trained on.
    """
    batches = PatchDataset(train_sources, batch_size, n_batches, seed, first_step, BN_STREAM,
                           scene_probabilities=probabilities)
    return recompute_batch_norm(model, (batches[i][0] for i in range(n_batches)))


def source_errors(model: keras.Model, picks, batch_size: int = 1024) -> dict:
    """``{scene name: prediction minus label at its validation pixels, (pixels,)}``."""
    from .epi import cut_patch_pairs
    from .evaluation import predict_batches

    errors = {}
    for source, ys, xs in picks:
        parts = []
        for start in range(0, ys.size, 8 * batch_size):
            y, x = ys[start:start + 8 * batch_size], xs[start:start + 8 * batch_size]
            px, py = cut_patch_pairs(source.stacks, y, x)
            parts.append(predict_batches(model, px, py, batch_size) - source.label[y, x])
        errors[source.name] = np.concatenate(parts) if parts else np.zeros(0, np.float32)
    return errors


def validation_errors(model: keras.Model, picks, batch_size: int = 1024) -> np.ndarray:
    """Prediction minus label at the fixed validation pixels, all scenes
    concatenated, shape (pixels,)."""
    return np.concatenate(list(source_errors(model, picks, batch_size).values()))


def validate(model: keras.Model, picks, batch_size: int = 1024) -> dict:
    """BadPix / MSE*100 / MAE over the fixed validation pixels (all scenes pooled)."""
    return metrics.summarise_errors(validation_errors(model, picks, batch_size))


def validation_logs(model: keras.Model, picks, batch_size: int = 1024) -> dict:
    """Epoch-log entries: ``val_<metric>`` over all validation pixels pooled
    and, with several validation scenes, ``val_<scene>_<metric>`` for each."""
    per_source = source_errors(model, picks, batch_size)
    logs = {f"val_{key}": float(value) for key, value in metrics.summarise_errors(
        np.concatenate(list(per_source.values()))).items() if key in METRIC_KEYS}
    if len(per_source) > 1:
        for name, errors in per_source.items():
            logs.update({f"val_{name}_{key}": float(value) for key, value in
                         metrics.summarise_errors(errors).items() if key in METRIC_KEYS})
    return logs


def monitor_choices(names) -> list:
    """The epoch-log keys that can pick ``best.keras`` (BadPix 0.07, pooled or per
    scene) for validation sources ``names``."""
    names = list(names)
    return ["val_badpix_0.07"] + ([f"val_{name}_badpix_0.07" for name in names]
                                  if len(names) > 1 else [])

def checkpoints_by_step(run_dir: Path) -> list:
    """``ckpt-<step>`` folders of a run folder, sorted by step number (oldest first)."""
    found = [(int(m.group(1)), p) for p in Path(run_dir).glob("ckpt-*")
             if p.is_dir() and (m := _CKPT.match(p.name))]
    return [p for _, p in sorted(found)]


def read_checkpoint_state(ckpt: Path) -> dict:
    """The run state of a checkpoint folder.

    Raises:
        RunFolderError: ``state.json`` or ``model.keras`` missing, or the state
            unreadable; the message says which.
    """
    state_file, model_file = ckpt / "state.json", ckpt / "model.keras"
    if not state_file.is_file():
        raise RunFolderError(f"{ckpt.name}: no state.json")
    if not model_file.is_file():
        raise RunFolderError(f"{ckpt.name}: no model.keras")
    try:
        state = json.loads(state_file.read_text())
        int(state["step"])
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
    for tmp in Path(run_dir).glob(".ckpt-*.tmp"):
        shutil.rmtree(tmp, ignore_errors=True)
    return removed


def _run_id_of_folder(run_dir: Path) -> str | None:
    saved = run_dir / "config.json"
    if not saved.is_file():
        return None
    try:
        return json.loads(saved.read_text()).get("run_id")
    except (ValueError, AttributeError, UnicodeDecodeError) as exc:
        raise RunFolderError(f"{saved}: unreadable run config ({exc}); pass --overwrite to "
                             "start a new run in this folder") from None


def save_checkpoint(run_dir: Path, model: keras.Model, state: dict,
                    keep: int = KEEP_CHECKPOINTS, model_file: Path | None = None) -> Path:
    """Model (weights + optimizer state) and run state, atomically (folder
    rename); then prune this run's older checkpoints to the newest ``keep``
    by step number. Checkpoints of another run id are never touched.

    Args:
        model_file: a ``.keras`` file of ``model`` saved just now, moved into
            the checkpoint instead of saving the model again.
    """
    final = run_dir / f"ckpt-{state['step']:09d}"
    tmp = run_dir / f".ckpt-{state['step']:09d}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    if model_file is None:
        model.save(tmp / "model.keras")
    else:
        os.replace(model_file, tmp / "model.keras")
    (tmp / "state.json").write_text(json.dumps(state, indent=2))
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    own = []
    for ckpt in checkpoints_by_step(run_dir):
        try:
            other = read_checkpoint_state(ckpt)
        except RunFolderError:
            continue                     # damaged: kept for the user to inspect
        if other.get("run_id") == state.get("run_id") and other["step"] <= state["step"]:
            own.append(ckpt)
    for old in own[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def _resume_point(run_dir: Path, log):
    """The newest complete checkpoint of the folder's run: (path, state, model)
    or None when the folder holds no run at all.

    Raises:
        RunFolderError: the folder holds a run but no checkpoint of it loads.
    """
    run_id = _run_id_of_folder(run_dir)
    problems = []
    for ckpt in reversed(checkpoints_by_step(run_dir)):
        try:
            state = read_checkpoint_state(ckpt)
            if run_id is not None and state.get("run_id", run_id) != run_id:
                raise RunFolderError(f"{ckpt.name}: belongs to run {state.get('run_id')}, "
                                     f"not this folder's run {run_id}")
            model = keras.saving.load_model(ckpt / "model.keras", safe_mode=True)
        except Exception as exc:  # a damaged .keras raises zipfile, JSON or Keras errors alike
            reason = (str(exc) or type(exc).__name__).splitlines()[0][:300]
            problems.append(reason if reason.startswith(ckpt.name) else f"{ckpt.name}: {reason}")
            log(f"--resume: skipping {problems[-1]}")
            continue
        if problems:
            log(f"--resume: falling back to {ckpt.name} (step {state['step']})")
        return ckpt, state, model
    if run_contents(run_dir):
        listed = "; ".join(problems) or "no checkpoint"
        raise RunFolderError(f"{run_dir}: --resume found no complete checkpoint ({listed}); "
                             "pass --overwrite to delete this run and start again")
    return None

def plot_progress(rows: list, path: Path) -> None:
    """PNG of training loss and validation BadPix 0.07 per epoch (rows of log.csv)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [int(r["epoch"]) + 1 for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.5))
    ax1.plot(epochs, [float(r["loss"]) for r in rows], "o-", label="train MAE")
    ax1.plot(epochs, [float(r["val_mae"]) for r in rows], "s-", label="val MAE")
    ax1.set_xlabel("epoch")
    ax1.set_ylabel("MAE (px)")
    ax1.legend()
    ax2.plot(epochs, [float(r["val_badpix_0.07"]) for r in rows], "o-", color="C3")
    ax2.set_xlabel("epoch")
    ax2.set_ylabel("val BadPix 0.07 (%)")
    fig.tight_layout()
    tmp = path.with_name(f".tmp-{path.name}")
    fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


# ------------------------------------------------------------------ callbacks

class PreciseBatchNorm(keras.callbacks.Callback):
    """At each epoch end, before validation: recompute the BN statistics over
    ``n_batches`` training batches (:func:`precise_batch_norm`), so that the
    validated and saved network is the one being trained (the rationale is at
    :func:`model.recompute_batch_norm`). Batch ``epoch * n_batches + i`` of the
    BN stream: the same statistics after a resume."""

    def __init__(self, train_sources: list, n_batches: int, batch_size: int, seed: int,
                 probabilities=None):
        super().__init__()
        self.train_sources, self.n_batches = train_sources, n_batches
        self.batch_size, self.seed = batch_size, seed
        self.probabilities = probabilities

    def on_epoch_end(self, epoch, logs=None):
        if logs is not None and not _finite(logs.get("loss")):
            return
        precise_batch_norm(self.model, self.train_sources, self.n_batches, self.batch_size,
                           self.seed, first_step=epoch * self.n_batches,
                           probabilities=self.probabilities)


class HCIValidation(keras.callbacks.Callback):
    """At each epoch end: BadPix 0.07/0.03/0.01, MSE*100 and MAE on the fixed
    validation pixels (:func:`validation_pixels`), written into the epoch logs
    (:func:`validation_logs`: :data:`VAL_KEYS` pooled, and per scene when there
    are several), so that later callbacks (CSVLogger, a user's) see them."""

    def __init__(self, picks, log=print):
        super().__init__()
        self.picks, self.log = picks, log

    def on_epoch_end(self, epoch, logs=None):
        if logs is None or not _finite(logs.get("loss")):
            return
        logs.update(validation_logs(self.model, self.picks))
        line = (f"epoch {epoch + 1}: loss {logs['loss']:.4f}  val MAE {logs['val_mae']:.4f}  "
                f"BadPix0.07 {logs['val_badpix_0.07']:.2f}  MSE*100 {logs['val_mse_x100']:.3f}")
        if len(self.picks) > 1:
            line += "  (" + ", ".join(f"{s.name} {logs[f'val_{s.name}_badpix_0.07']:.2f}"
                                      for s, _, _ in self.picks) + ")"
        self.log(line)


def _finite(value) -> bool:
    return value is not None and math.isfinite(float(value))


class RunCheckpoint(keras.callbacks.Callback):
    """The run folder's state: step counting, a checkpoint every
    ``checkpoint_every`` steps and at each epoch end, ``best.keras`` (lowest
    ``monitor``) and ``last.keras``; adds ``step``, ``seconds`` and ``lr``
    to the epoch logs and makes ``loss`` the mean over the whole epoch when the
    epoch began before a resume. Must come after :class:`HCIValidation`.

    Args:
        run_dir: the run folder.
        state: the run state (``step``, ``epochs_done``, ``best``, ``elapsed``,
            ``run_id``, ``epoch_loss_sum``, ``epoch_loss_count``), updated in place.
        checkpoint_every: steps between mid-epoch checkpoints.
    """

    def __init__(self, run_dir: Path, state: dict, checkpoint_every: int, log=print,
                 monitor: str = "val_badpix_0.07", ema: bool = False):
        super().__init__()
        self.run_dir, self.state, self.every, self.log = Path(run_dir), state, checkpoint_every, log
        self.monitor, self.ema = monitor, ema
        self._segment_start = self._started = None
        self.saved_step = None

    def on_train_begin(self, logs=None):
        self._started = time.perf_counter() - self.state["elapsed"]

    def on_epoch_begin(self, epoch, logs=None):
        self._segment_start = self.state["step"]

    def _running_loss(self, logs) -> tuple[float, int]:
        """(sum, count) of the batch losses of the current epoch so far."""
        seen = self.state["step"] - self._segment_start
        mean = float(logs.get("loss", 0.0)) if logs else 0.0
        return (self.state["epoch_loss_sum"] + mean * seen,
                self.state["epoch_loss_count"] + seen)

    def _diverged(self, loss) -> bool:
        """Stop the run (no save) when ``loss`` is far above the run's lowest epoch loss."""
        lowest = self.state.get("lowest_loss")
        if lowest is None or loss <= DIVERGENCE_FACTOR * lowest:
            return False
        self.log(f"step {self.state['step']}: loss {loss:.4g} is over {DIVERGENCE_FACTOR:g}x the "
                 f"run's lowest epoch loss ({lowest:.4g}): diverged; stopping without saving "
                 "(lower --lr and --resume from the last checkpoint)")
        self.model.stop_training = True
        return True

    def on_train_batch_end(self, batch, logs=None):
        self.state["step"] += 1
        if not _finite((logs or {}).get("loss")):
            return
        last_of_epoch = batch + 1 == self.params.get("steps")
        if not last_of_epoch and self.state["step"] % self.every == 0:
            if not self._diverged(float(logs["loss"])):
                self.save(logs)

    def save(self, logs=None) -> None:
        """Checkpoint now (mid-epoch: with the epoch's running loss)."""
        if self.saved_step == self.state["step"]:
            return
        total, count = self._running_loss(logs)
        state = dict(self.state, epoch_loss_sum=total, epoch_loss_count=count,
                     elapsed=time.perf_counter() - self._started, ema_in_model=False)
        save_checkpoint(self.run_dir, self.model, state)
        self.saved_step = self.state["step"]

    def on_epoch_end(self, epoch, logs=None):
        logs = logs if logs is not None else {}
        if not _finite(logs.get("loss")):
            self.log(f"epoch {epoch + 1}: loss {logs.get('loss')}: not saved")
            return
        total, count = self._running_loss(logs)
        if self._diverged(total / max(count, 1)):
            return
        lowest = min(total / max(count, 1), self.state.get("lowest_loss") or math.inf)
        self.state.update(epochs_done=epoch + 1, epoch_loss_sum=0.0, epoch_loss_count=0,
                          elapsed=time.perf_counter() - self._started, lowest_loss=lowest)
        logs.update(loss=total / max(count, 1), step=self.state["step"],
                    seconds=round(self.state["elapsed"], 1), lr=learning_rate(self.model))
        score = logs.get(self.monitor)
        # One serialisation serves best.keras, last.keras and the checkpoint (each
        # save walks every layer: most of an epoch end's time on small models).
        # best.keras is written before the checkpoint that records its score.
        saved = self.run_dir / ".tmp-epoch-end.keras"
        self.model.save(saved)
        payload = saved.read_bytes()
        if score is not None and (self.state["best"] is None or score < self.state["best"]):
            self.state["best"] = float(score)
            write_atomic(self.run_dir / "best.keras", payload)
        write_atomic(self.run_dir / "last.keras", payload)
        # SwapEMAWeights runs first: at an epoch end the model holds the average.
        save_checkpoint(self.run_dir, self.model, dict(self.state, ema_in_model=self.ema),
                        model_file=saved)
        self.saved_step = self.state["step"]


class StopOnSignal(keras.callbacks.Callback):
    """SIGTERM or SIGINT (Ctrl-C) stops the run at the end of the current step,
    after ``checkpoint.save()``, by raising :class:`TrainingInterrupted`. A
    second SIGINT raises KeyboardInterrupt at once. Installed for the duration
    of ``fit`` (a process started in the background inherits SIGINT ignored;
    this handler takes it anyway)."""

    def __init__(self, checkpoint: RunCheckpoint, log=print):
        super().__init__()
        self.checkpoint, self.log = checkpoint, log
        self.received = None
        self._previous = {}

    def _handle(self, signum, frame):
        if self.received is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.received = signum

    def on_train_begin(self, logs=None):
        for signum in (signal.SIGTERM, signal.SIGINT):
            self._previous[signum] = signal.signal(signum, self._handle)

    def on_train_end(self, logs=None):
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}

    def on_train_batch_end(self, batch, logs=None):
        if self.received is not None:
            self.log(f"\n{signal.Signals(self.received).name} at step "
                     f"{self.checkpoint.state['step']}: saving a checkpoint")
            self.checkpoint.save(logs)
            save_model_atomic(self.model, self.checkpoint.run_dir / "last.keras")
            self.on_train_end()
            raise TrainingInterrupted(self.checkpoint.state["step"])


class ProgressPlot(keras.callbacks.Callback):
    """After each epoch, ``progress.png`` from log.csv (after CSVLogger)."""

    def __init__(self, log_path: Path, png_path: Path):
        super().__init__()
        self.log_path, self.png_path = Path(log_path), Path(png_path)

    def on_epoch_end(self, epoch, logs=None):
        rows = [r for r in read_log(self.log_path) if r.get("val_mae") not in (None, "", "NA")]
        if rows:
            plot_progress(rows, self.png_path)


def swap_ema_weights(model: keras.Model) -> None:
    """Exchange the model's weights with its optimizer's moving average
    (through ``keras.callbacks.SwapEMAWeights``, which does it at test begin)."""
    swap = keras.callbacks.SwapEMAWeights()
    swap.set_model(model)
    swap.on_test_begin()


def save_model_atomic(model: keras.Model, path: Path) -> None:
    """``model.save(path)`` to a temporary name, then renamed into place."""
    tmp = path.with_name(f".tmp-{path.name}")
    model.save(tmp)
    os.replace(tmp, path)


def read_log(path: Path) -> list:
    """Rows of a log.csv (dicts of strings); a truncated last line is dropped."""
    if not Path(path).is_file():
        return []
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        return [row for row in reader
                if None not in row.values() and None not in row and row.get("epoch")]


def _truncate_log(path: Path, epochs_done: int) -> None:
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


def epoch_segments(step: int, total: int, steps_per_epoch: int) -> list:
    """The ``model.fit`` calls that take a run from ``step`` to ``total``.

    ``fit`` runs whole epochs of one length, so a run resumed mid-epoch, and a
    total that is not a multiple of the epoch, need more than one call.

    Returns:
        [(first_epoch, epochs, steps_per_epoch)]: each a fit over epochs
        ``first_epoch .. first_epoch + epochs - 1`` of ``steps_per_epoch`` steps.
    """
    segments = []
    while step < total:
        epoch, into = divmod(step, steps_per_epoch)
        length = min(steps_per_epoch - into, total - step)
        if into == 0 and length == steps_per_epoch:
            whole = (total - step) // steps_per_epoch
            segments.append((epoch, whole, steps_per_epoch))
            step += whole * steps_per_epoch
        else:
            segments.append((epoch, 1, length))
            step += length
    return segments


def initial_weights(cfg: TrainConfig, log=print):
    """The model file of ``cfg.init_weights`` and ``cfg`` with its view order.

    Weights expect ``input_y`` in the order they were trained with, so a run
    from them trains on patches cut that way: the default order (top-first)
    yields to the file's own (bottom-first for the authors' Keras-2 file);
    any other order in ``cfg`` that differs from the file's is refused.

    Returns:
        (cfg, source): ``cfg`` with ``model.input_y_order`` (and so the
        cache's patch order) set to the file's; ``source`` the loaded model.

    Raises:
        TrainConfigError: a non-default ``cfg.model.input_y_order`` that
            differs from the file's.
        WeightsError: the file cannot be loaded.
    """
    from .config import TRAINING_ORDER
    from .weights import load_model_file

    source, source_cfg, _ = load_model_file(cfg.init_weights)
    order = source_cfg.input_y_order
    if cfg.model.input_y_order != order:
        if cfg.model.input_y_order != TRAINING_ORDER:
            raise TrainConfigError(
                f"--init-weights {cfg.init_weights} expects input_y {order}, but the run asks "
                f"for {cfg.model.input_y_order}; drop --input-y-order to train in the file's order")
        log(f"--init-weights {cfg.init_weights}: input_y {order}, the file's order, for the "
            "patches of this run and the models it saves")
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, input_y_order=order))
    return cfg, source


def _copy_weights(model: keras.Model, source: keras.Model, path) -> None:
    """Weights of ``source`` (loaded from ``path``) into ``model``, by layer name."""
    from .weights import WeightsError

    for layer in model.layers:
        if layer.weights:
            try:
                layer.set_weights(source.get_layer(layer.name).get_weights())
            except ValueError as exc:
                raise WeightsError(f"{path}: layer {layer.name} does not fit: {exc}") from None


def train(cfg: TrainConfig, resume: bool = False, log=print, overwrite: bool = False,
          callbacks=(), verbose="auto") -> dict:
    """Run (or resume) training with ``model.fit``.

    Args:
        cfg: :class:`TrainConfig`; its precision is applied here (the global
            dtype policy); its backend must be the one Keras runs on.
        resume: continue from the newest complete ``ckpt-*`` of the run in
            ``cfg.run_dir`` (same step, optimizer state and batch stream),
            falling back to older ones. A ``cfg.lr`` other than the
            checkpoint's replaces the optimizer's rate from that step on (a
            step decay; log.csv's ``lr`` column records it).
        log: where progress lines go.
        overwrite: delete the run already in ``cfg.run_dir`` (not its cache)
            and start a new one.
        callbacks: more ``keras.callbacks.Callback`` objects, run after this
            module's (they see ``val_*``, ``step``, ``seconds``, ``lr``).
        verbose: ``model.fit``'s progress bar setting.

    Returns:
        ``{"step", "best_badpix", "interrupted", "run_id", "history"}``
        (``history``: the epoch logs of this call, oldest first).

    Raises:
        RunFolderError: the folder holds a run and neither ``resume`` nor
            ``overwrite`` is set, both are set, nothing of the run resumes, or
            it holds checkpoints but no config.json.
        TrainConfigError: ``cfg.backend`` is not the backend Keras runs on,
            ``cfg.monitor`` or ``cfg.scene_share`` names no source of this
            run, or a resume that changes the architecture or the data, or
            asks for fewer steps than its checkpoint has done.
        LockError: another process is training in ``cfg.run_dir``.
        CacheError: see :func:`cache.ensure_cache` (checked before the build:
            a test scene as a validation source).
    """
    run_dir = Path(cfg.run_dir)
    running = keras.backend.backend()
    if cfg.backend is not None and cfg.backend != running:
        raise TrainConfigError(f"TrainConfig.backend is {cfg.backend!r} but Keras runs on "
                               f"{running!r}; the backend is chosen before Keras is imported "
                               "(KERAS_BACKEND, or train.py --backend)")
    cfg = dataclasses.replace(cfg, backend=running)
    if resume and overwrite:
        raise RunFolderError(f"{run_dir}: --resume and --overwrite exclude each other")
    # Every check that needs no model and no cache, before anything is written.
    train_names, val_names = cache_lib.source_names(cfg.data)
    if cfg.monitor not in monitor_choices(val_names):
        raise TrainConfigError(f"TrainConfig.monitor {cfg.monitor!r} is not a validation score of "
                               f"this run; choose from {monitor_choices(val_names)}")
    try:
        probabilities = scene_probabilities(train_names, parse_scene_shares(cfg.scene_share))
    except ValueError as exc:
        raise TrainConfigError(f"TrainConfig.scene_share {list(cfg.scene_share)}: {exc}") from None
    with contextlib.ExitStack() as held:
        try:
            held.enter_context(locks.exclusive(run_dir / LOCK_FILE, f"run folder {run_dir}", log))
        except LockError:
            raise
        except OSError as exc:
            raise RunFolderError(f"{run_dir}: cannot write there ({exc.strerror or exc})") from None
        return _train_locked(cfg, resume, overwrite, log, callbacks, verbose, probabilities)


def _check_resume(run_dir: Path, cfg: TrainConfig) -> None:
    """Refuse a resume whose folder lacks its config, or that changes what a
    resumed run cannot change (the architecture, the training data).

    Raises:
        RunFolderError: checkpoints without config.json.
        TrainConfigError: the model or data settings differ from config.json's.
    """
    saved = read_run_config(run_dir)
    if saved is None:
        if checkpoints_by_step(run_dir):
            raise RunFolderError(f"{run_dir}: holds checkpoints but no config.json, so the run's "
                                 "settings are unknown; restore config.json, or pass --overwrite "
                                 "to delete the run and start again")
        return
    changed = [f"model.{f.name}" for f in dataclasses.fields(ModelConfig)
               if getattr(saved.model, f.name) != getattr(cfg.model, f.name)]
    changed += [f"data.{f.name}" for f in dataclasses.fields(CacheSettings)
                if f.name != "data_dir" and getattr(saved.data, f.name) != getattr(cfg.data, f.name)]
    if changed:
        raise TrainConfigError(f"{run_dir}: a resumed run keeps its architecture and training "
                               f"data; these differ from its config.json: {', '.join(changed)} "
                               "(start a new run with --run-dir, or --overwrite)")


def _train_locked(cfg: TrainConfig, resume: bool, overwrite: bool, log, callbacks, verbose,
                  probabilities) -> dict:
    """:func:`train` once the run folder's lock is held."""
    run_dir = Path(cfg.run_dir)
    if resume:
        _check_resume(run_dir, cfg)
    existing = run_contents(run_dir)
    if existing and not (resume or overwrite):
        raise RunFolderError(
            f"{run_dir} already holds a run ({', '.join(existing[:6])}"
            f"{', ...' if len(existing) > 6 else ''}); pass --resume to continue it or "
            "--overwrite to delete it and start again")
    if overwrite and existing:
        clear_run(run_dir)
        log(f"--overwrite: removed {len(existing)} item(s) of the previous run in {run_dir}")
    run_dir.mkdir(parents=True, exist_ok=True)
    runtime.set_precision(cfg.precision)
    point = source = None
    if resume:
        with _strategy_scope(cfg):
            point = _resume_point(run_dir, log)
    if point is not None:
        state, model = point[1], point[2]
        if cfg.steps < state["step"]:
            raise TrainConfigError(f"{run_dir}: the run's checkpoint is at step {state['step']}; "
                                   f"--steps {cfg.steps} would train nothing (give more steps)")
        if config_from_model(model) != cfg.model:
            raise TrainConfigError(f"{run_dir}: the checkpoint's model ({config_from_model(model)}) "
                                   f"is not the one config.json describes ({cfg.model})")
    if point is None and cfg.init_weights:
        cfg, source = initial_weights(cfg, log)
    cache_path = Path(cfg.cache) if cfg.cache else run_dir / "cache.h5"
    cache_lib.ensure_cache(cache_path, cfg.data, log=log)
    train_sources, val_sources, _ = cache_lib.load_cache(cache_path, cache_lib.fingerprint(cfg.data))
    picks = validation_pixels(val_sources, cfg.val_pixels, hci.EVAL_BORDER, cfg.seed)
    selfsup = any(not np.isfinite(levels[0].label).any() for levels in train_sources)

    if point is not None:
        ckpt, state, model = point
        state.setdefault("run_id", _run_id_of_folder(run_dir) or uuid.uuid4().hex[:12])
        log(f"resuming from {ckpt.name} (step {state['step']})")
        trained_ema = model.optimizer.ema_momentum if model.optimizer.use_ema else 0.0
        if not math.isclose(trained_ema, cfg.ema_momentum):
            raise TrainConfigError(f"{run_dir}: the run was made with ema_momentum "
                                   f"{trained_ema:g}; it resumes with the same --ema-momentum, "
                                   f"not {cfg.ema_momentum:g}")
        if state.get("ema_in_model"):
            swap_ema_weights(model)   # an epoch-end checkpoint holds the average in the model
        trained_lr = learning_rate(model)
        scheduled = isinstance(model.optimizer._learning_rate,
                               keras.optimizers.schedules.LearningRateSchedule)
        if cfg.lr_schedule == "cosine":
            # Rebuilt from cfg, so a changed --steps/--lr/--lr-final takes
            # effect; the optimizer's iteration count carries the position.
            model.optimizer.learning_rate = learning_rate_of(cfg)
            if not math.isclose(trained_lr, learning_rate(model), rel_tol=1e-6):
                log(f"learning rate {trained_lr:g} -> {learning_rate(model):g} (cosine schedule) "
                    f"from step {state['step']}")
        elif scheduled:
            raise TrainConfigError(f"{run_dir}: the run was made with a learning-rate schedule; "
                                   "it resumes with --lr-schedule cosine")
        elif not math.isclose(trained_lr, cfg.lr, rel_tol=1e-6):
            # A step decay by hand: the optimizer's accumulators are kept.
            model.optimizer.learning_rate = cfg.lr
            log(f"learning rate {trained_lr:g} -> {cfg.lr:g} from step {state['step']}")
    else:
        if resume:
            log(f"--resume: {run_dir} holds no run yet, starting fresh")
        keras.utils.set_random_seed(cfg.seed)
        with _strategy_scope(cfg):
            model = build_model(cfg.model, batch_norm="fused" if cfg.fused_bn else "layer")
            if source is not None:
                _copy_weights(model, source, cfg.init_weights)
            compile_model(model, learning_rate_of(cfg),
                          cfg.photometric_weight if selfsup else None, cfg.ema_momentum)
        state = {"step": 0, "epochs_done": 0, "epoch_loss_sum": 0.0, "epoch_loss_count": 0,
                 "best": None, "elapsed": 0.0, "run_id": uuid.uuid4().hex[:12]}
    state.setdefault("best", state.pop("best_badpix", None))
    write_atomic(run_dir / "config.json", json.dumps(
        {"run_id": state["run_id"], **cfg.to_dict()}, indent=2).encode())
    _truncate_log(run_dir / "log.csv", state["epochs_done"])

    checkpoint = RunCheckpoint(run_dir, state, cfg.checkpoint_every, log, cfg.monitor,
                               ema=bool(cfg.ema_momentum))
    # First, so that BN statistics, validation and the saved files see the average.
    ours = [keras.callbacks.SwapEMAWeights(swap_on_epoch=True)] if cfg.ema_momentum else []
    if cfg.bn_batches:
        ours.append(PreciseBatchNorm(train_sources, cfg.bn_batches, cfg.batch_size, cfg.seed,
                                     probabilities))
    ours += [HCIValidation(picks, log), checkpoint,
             keras.callbacks.CSVLogger(str(run_dir / "log.csv"), append=True),
             ProgressPlot(run_dir / "log.csv", run_dir / "progress.png"),
             keras.callbacks.TerminateOnNaN(), StopOnSignal(checkpoint, log)]
    history = []
    interrupted = False
    try:
        for first_epoch, epochs, steps in epoch_segments(state["step"], cfg.steps,
                                                         cfg.steps_per_epoch):
            data = PatchDataset(train_sources, cfg.batch_size, epochs * steps, cfg.seed,
                                state["step"], TRAIN_STREAM, packed=selfsup,
                                augment=AugmentSettings() if cfg.augment else None,
                                scene_probabilities=probabilities)
            fitted = model.fit(data, epochs=first_epoch + epochs, initial_epoch=first_epoch,
                               steps_per_epoch=steps, shuffle=False, verbose=verbose,
                               callbacks=ours + list(callbacks))
            history += [{k: v[i] for k, v in fitted.history.items()}
                        for i in range(len(fitted.epoch))]
            if model.stop_training:          # TerminateOnNaN (or a user's callback)
                break
    except TrainingInterrupted:
        interrupted = True
    return {"step": state["step"], "best_badpix": state["best"], "interrupted": interrupted,
            "run_id": state["run_id"], "history": history}
