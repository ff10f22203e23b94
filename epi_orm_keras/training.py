"""The paper's training recipe (the authors' training script; paper Sec. 4.1).

RMSprop (lr 1e-4), MAE loss, batch 128, 5,000 steps per epoch, a fresh random
batch per step from the offline cache (:mod:`epi_orm_keras.cache`), validation
after every epoch (BadPix 0.07/0.03/0.01, MSE*100, MAE on a fixed set of
validation pixels), the best-by-BadPix0.07 weights kept. One deviation: before
each validation the BN statistics are recomputed over ``bn_batches`` training
batches with the weights fixed (:func:`precise_batch_norm`; 0 keeps the
original's moving averages), which the saved weights then carry.

A run folder holds: ``config.json`` (the resolved config and the run's id),
``log.csv`` (one row per epoch), ``progress.png``, ``best.weights.h5`` (+
``best.config.json``), ``last.weights.h5`` and ``ckpt-<step>/`` (model with
optimizer state, data RNG state, step counter, run id) from which ``--resume``
continues.

A run folder is never clobbered: starting in a folder that holds a run needs
``resume=True`` (continue it) or ``overwrite=True`` (delete it first);
resuming takes the newest complete checkpoint of the folder's run, falling
back to older ones; only that run's checkpoints are pruned, by step number.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import signal
import re
import time
import uuid
from pathlib import Path

import keras
import numpy as np

from . import cache as cache_lib
from . import metrics
from .config import ModelConfig
from .io import write_atomic
from .model import build_model, recompute_batch_norm
from .weights import save_config

RUN_FILES = ("config.json", "log.csv", "progress.png", "best.weights.h5", "best.config.json",
             "last.weights.h5", "last.config.json")
"""The files of a run folder besides its checkpoints (the cache is not part of a run)."""

KEEP_CHECKPOINTS = 2
"""Checkpoints kept per run: the newest and one to fall back on if it is damaged."""

_CKPT = re.compile(r"^ckpt-(\d+)$")


class RunFolderError(ValueError):
    """A run folder that cannot be started or resumed as asked; names the folder."""


CSV_FIELDS = ("epoch", "step", "loss", "val_mae", "val_badpix_0.07", "val_badpix_0.03",
              "val_badpix_0.01", "val_mse_x100", "seconds", "lr")


@dataclasses.dataclass
class TrainConfig:
    """Resolved training settings (saved as ``config.json`` in the run folder).

    Defaults are the paper's: 150 epochs x 5,000 steps = 750k iterations,
    batch 128, RMSprop lr 1e-4, MAE, EPIR with 8 refocus levels. ``fused_bn``
    trains with :class:`layers.BatchNormalization` (TensorFlow's fused BN
    kernel; same weights files) instead of Keras' layer.
    """

    run_dir: str = "runs/epi_orm"
    data_dir: str | None = None
    cache: str | None = None
    epochs: int = 150
    steps_per_epoch: int = 5000
    total_steps: int | None = None
    batch_size: int = 128
    lr: float = 1e-4
    refocus: int = 8
    synthetic: int = 0
    synthetic_size: tuple = (512, 512)
    val_scenes: tuple = ("synthetic",)
    val_pixels: int = 8192
    seed: int = 0
    precision: str = "fp32"
    backend: str = "tensorflow"
    distribute: bool = False
    checkpoint_every: int = 500
    init_weights: str | None = None
    bn_batches: int = 100
    fused_bn: bool = False
    model: dict = dataclasses.field(default_factory=lambda: ModelConfig().to_dict())

    @property
    def steps(self) -> int:
        return self.total_steps if self.total_steps is not None else self.epochs * self.steps_per_epoch

    def cache_settings(self) -> cache_lib.CacheSettings:
        cfg = ModelConfig.from_dict(self.model)
        return cache_lib.CacheSettings(data_dir=self.data_dir, refocus=self.refocus,
                                       synthetic=self.synthetic,
                                       synthetic_size=tuple(self.synthetic_size),
                                       val_scenes=tuple(self.val_scenes),
                                       patch_width=cfg.patch_width, n_views=cfg.n_views)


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


def compile_model(model: keras.Model, lr: float) -> None:
    """RMSprop(lr) with the MAE loss, as the original."""
    model.compile(optimizer=keras.optimizers.RMSprop(learning_rate=lr), loss="mae")


def learning_rate(model: keras.Model) -> float:
    """The compiled optimizer's current learning rate."""
    return float(keras.ops.convert_to_numpy(model.optimizer.learning_rate))


def validation_pixels(val_sources: list, n_pixels: int, border: int, seed: int):
    """Fixed validation pixels: per validation scene, ``n_pixels`` (or all)
    centres drawn once from the HCI evaluation region (border excluded)."""
    rng = np.random.default_rng(seed + 7919)
    picks = []
    for levels in val_sources:
        source = levels[0]
        height, width = source.stacks.shape
        ys, xs = np.mgrid[border:height - border, border:width - border]
        ys, xs = ys.ravel(), xs.ravel()
        if n_pixels and n_pixels < ys.size:
            sel = rng.choice(ys.size, n_pixels, replace=False)
            ys, xs = ys[sel], xs[sel]
        finite = np.isfinite(source.label[ys, xs])
        picks.append((source, ys[finite], xs[finite]))
    return picks


def precise_batch_norm(model: keras.Model, train_sources: list, n_batches: int, batch_size: int,
                       seed) -> int:
    """Recompute the BN statistics over ``n_batches`` fresh training batches of
    ``batch_size`` (:func:`model.recompute_batch_norm`). The batches come from
    their own generator, ``np.random.default_rng(seed)``; training seeds it
    with (seed, epoch) so its batch stream is the same with or without it.
    """
    sampler = cache_lib.PatchSampler(train_sources, np.random.default_rng(seed))
    batches = (list(sampler.sample(batch_size)[:2]) for _ in range(n_batches))
    return recompute_batch_norm(model, batches)


def validation_errors(model: keras.Model, picks, batch_size: int = 1024) -> np.ndarray:
    """Prediction minus label at the fixed validation pixels, all scenes
    concatenated, shape (pixels,)."""
    from .epi import cut_patch_pairs
    from .evaluation import predict_batches

    errors = []
    for source, ys, xs in picks:
        for start in range(0, ys.size, 8 * batch_size):
            y, x = ys[start:start + 8 * batch_size], xs[start:start + 8 * batch_size]
            px, py = cut_patch_pairs(source.stacks, y, x)
            errors.append(predict_batches(model, px, py, batch_size) - source.label[y, x])
    return np.concatenate(errors)


def validate(model: keras.Model, picks, batch_size: int = 1024) -> dict:
    """BadPix / MSE*100 / MAE over the fixed validation pixels (all scenes pooled)."""
    return metrics.summarise_errors(validation_errors(model, picks, batch_size))


# ------------------------------------------------------------------ run state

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
                    keep: int = KEEP_CHECKPOINTS) -> Path:
    """Model (weights + optimizer state) and run state, atomically (folder
    rename); then prune this run's older checkpoints to the newest ``keep``
    by step number. Checkpoints of another run id are never touched."""
    final = run_dir / f"ckpt-{state['step']:09d}"
    tmp = run_dir / f".ckpt-{state['step']:09d}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    model.save(tmp / "model.keras")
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


def _save_weights_atomic(model: keras.Model, path: Path) -> None:
    tmp = path.with_name(f".tmp-{path.name}")
    model.save_weights(tmp)
    os.replace(tmp, path)


def _read_log(path: Path) -> list:
    if not path.is_file():
        return []
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def _write_log(path: Path, rows: list) -> None:
    import io as _io

    buffer = _io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_FIELDS)
    writer.writeheader()
    for row in rows:
        writer.writerow({k: row[k] for k in CSV_FIELDS})
    write_atomic(path, buffer.getvalue().encode())


def plot_progress(rows: list, path: Path) -> None:
    """PNG of training loss and validation BadPix 0.07 per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [int(r["epoch"]) for r in rows]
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


class _Stop(Exception):
    """Raised by the SIGTERM handler to stop like Ctrl-C."""


def train(cfg: TrainConfig, resume: bool = False, log=print, overwrite: bool = False) -> dict:
    """Run (or resume) training.

    Args:
        cfg: :class:`TrainConfig`.
        resume: continue from the newest complete ``ckpt-*`` of the run in
            ``cfg.run_dir`` (same step count, optimizer state and data RNG),
            falling back to older ones. A ``cfg.lr`` other than the
            checkpoint's replaces the optimizer's rate from that step on (a
            step decay; log.csv's ``lr`` column records it).
        log: where progress lines go.
        overwrite: delete the run already in ``cfg.run_dir`` (not its cache)
            and start a new one.

    Returns:
        ``{"step", "best_badpix", "interrupted", "rows", "run_id"}``.

    Raises:
        RunFolderError: the folder holds a run and neither ``resume`` nor
            ``overwrite`` is set, both are set, or nothing of the run resumes.
    """
    run_dir = Path(cfg.run_dir)
    if resume and overwrite:
        raise RunFolderError(f"{run_dir}: --resume and --overwrite exclude each other")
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
    point = None
    if resume:
        with _strategy_scope(cfg):
            point = _resume_point(run_dir, log)
    model_cfg = ModelConfig.from_dict(cfg.model)
    cache_path = Path(cfg.cache) if cfg.cache else run_dir / "cache.h5"
    settings = cfg.cache_settings()
    cache_lib.ensure_cache(cache_path, settings, log=log)
    train_sources, val_sources, _ = cache_lib.load_cache(cache_path, cache_lib.fingerprint(settings))
    picks = validation_pixels(val_sources, cfg.val_pixels, metrics.EVAL_BORDER, cfg.seed)

    if point is not None:
        ckpt, state, model = point
        # Checkpoints written before run ids: adopt the folder's run as this one.
        state.setdefault("run_id", _run_id_of_folder(run_dir) or uuid.uuid4().hex[:12])
        rng = np.random.default_rng()
        rng.bit_generator.state = state["rng"]
        log(f"resuming from {ckpt.name} (step {state['step']})")
        trained_lr = learning_rate(model)
        if not math.isclose(trained_lr, cfg.lr, rel_tol=1e-6):
            # A step decay by hand: the optimizer's accumulators are kept.
            model.optimizer.learning_rate = cfg.lr
            log(f"learning rate {trained_lr:g} -> {cfg.lr:g} from step {state['step']}")
    else:
        if resume:
            log(f"--resume: {run_dir} holds no run yet, starting fresh")
        keras.utils.set_random_seed(cfg.seed)
        with _strategy_scope(cfg):
            model = build_model(model_cfg, batch_norm="fused" if cfg.fused_bn else "layer")
            if cfg.init_weights:
                model.load_weights(cfg.init_weights)
            compile_model(model, cfg.lr)
        trained_lr = cfg.lr
        rng = np.random.default_rng(cfg.seed)
        state = {"step": 0, "epochs_done": 0, "epoch_loss_sum": 0.0, "epoch_loss_count": 0,
                 "best_badpix": None, "elapsed": 0.0, "run_id": uuid.uuid4().hex[:12]}
    write_atomic(run_dir / "config.json", json.dumps(
        {"run_id": state["run_id"], **dataclasses.asdict(cfg)}, indent=2).encode())
    save_config(model_cfg, run_dir / "best.weights.h5")
    save_config(model_cfg, run_dir / "last.weights.h5")
    # Keep only the epochs the checkpoint has seen: no duplicated rows after a crash.
    rows = [r for r in _read_log(run_dir / "log.csv") if int(r["epoch"]) <= state["epochs_done"]]
    for row in rows:
        # Logs written before the lr column: the rate was then constant.
        if not row.get("lr"):
            row["lr"] = trained_lr
    sampler = cache_lib.PatchSampler(train_sources, rng)

    def on_term(signum, frame):
        raise _Stop()

    previous = signal.signal(signal.SIGTERM, on_term)
    # A process started in the background inherits SIGINT ignored; Ctrl-C must
    # still stop with a checkpoint.
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    interrupted = False
    total = cfg.steps
    start = time.perf_counter() - state["elapsed"]
    bar = None
    try:
        while state["step"] < total:
            in_epoch = state["step"] - state["epochs_done"] * cfg.steps_per_epoch
            epoch_len = min(cfg.steps_per_epoch, total - state["epochs_done"] * cfg.steps_per_epoch)
            if bar is None:
                log(f"epoch {state['epochs_done'] + 1}/{math.ceil(total / cfg.steps_per_epoch)}")
                bar = keras.utils.Progbar(epoch_len)
                if in_epoch:
                    bar.update(in_epoch)
            px, py, labels = sampler.sample(cfg.batch_size)
            loss = float(np.asarray(model.train_on_batch([px, py], labels)).reshape(-1)[0])
            state["step"] += 1
            state["epoch_loss_sum"] += loss
            state["epoch_loss_count"] += 1
            bar.update(in_epoch + 1, values=[("loss", loss)])
            if in_epoch + 1 == epoch_len:
                state["epochs_done"] += 1
                if cfg.bn_batches:
                    precise_batch_norm(model, train_sources, cfg.bn_batches, cfg.batch_size,
                                       (cfg.seed, state["epochs_done"]))
                val = validate(model, picks)
                state["elapsed"] = time.perf_counter() - start
                row = {"epoch": state["epochs_done"], "step": state["step"],
                       "loss": state["epoch_loss_sum"] / max(state["epoch_loss_count"], 1),
                       "val_mae": val["mae"], "seconds": round(state["elapsed"], 1),
                       "lr": learning_rate(model),
                       **{f"val_{k}": val[k] for k in ("badpix_0.07", "badpix_0.03",
                                                       "badpix_0.01", "mse_x100")}}
                rows.append(row)
                log(f"epoch {row['epoch']}: loss {row['loss']:.4f}  val MAE {val['mae']:.4f}  "
                    f"BadPix0.07 {val['badpix_0.07']:.2f}  MSE*100 {val['mse_x100']:.3f}")
                state["epoch_loss_sum"], state["epoch_loss_count"] = 0.0, 0
                if state["best_badpix"] is None or val["badpix_0.07"] < state["best_badpix"]:
                    state["best_badpix"] = val["badpix_0.07"]
                    _save_weights_atomic(model, run_dir / "best.weights.h5")
                _save_weights_atomic(model, run_dir / "last.weights.h5")
                _write_log(run_dir / "log.csv", rows)
                plot_progress(rows, run_dir / "progress.png")
                state["rng"] = rng.bit_generator.state
                save_checkpoint(run_dir, model, state)
                bar = None
            elif state["step"] % cfg.checkpoint_every == 0:
                state["elapsed"] = time.perf_counter() - start
                state["rng"] = rng.bit_generator.state
                save_checkpoint(run_dir, model, state)
    except (KeyboardInterrupt, _Stop):
        interrupted = True
        log(f"\ninterrupted at step {state['step']}: saving a checkpoint")
        state["elapsed"] = time.perf_counter() - start
        state["rng"] = rng.bit_generator.state
        save_checkpoint(run_dir, model, state)
        _save_weights_atomic(model, run_dir / "last.weights.h5")
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)
    return {"step": state["step"], "best_badpix": state["best_badpix"], "interrupted": interrupted,
            "rows": rows, "run_id": state["run_id"]}
