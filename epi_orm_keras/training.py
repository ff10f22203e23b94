"""The paper's training recipe (Sec. 4.1) through ``model.fit``: RMSprop,
MAE, batch 128, fresh batches from the patch cache, validation after every
epoch, the best model by BadPix 0.07 kept in a run folder. A study changes
it only from above, through :class:`TrainingHooks`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import sys
import uuid
import warnings
from collections.abc import Callable
from pathlib import Path

import keras
import numpy as np

from . import cache as cache_lib
from . import hci, locks, plan, teacher
from .config import CacheSettings, ModelConfig, TrainConfig, TrainConfigError
from .errors import RuntimeSettingError
from .formats import write_atomic
from .locks import LockError
from .model import build_model
from .optimizer import compile_model, learning_rate_of
from .callbacks import EpochLine, ProgressPlot, RunCheckpoint, StopOnSignal
from .run_folder import (LOCK_FILE, RunFolderError, RunState, TrainingInterrupted,
                         checkpoints_by_step, clear_run, learning_rate, newest_step,
                         RunRecord, read_run_config, read_run_record, remove_stale_temps,
                         resume_point, run_contents, truncate_log)
from .sampling import TRAIN_STREAM, PatchDataset
from .sources import SourceKind, source_names, training_scenes
from .validation import HCIValidation, PreciseBatchNorm, monitor_choices, validation_pixels


@dataclasses.dataclass(frozen=True)
class TrainingHooks:
    """The one seam through which a study changes training; ``TrainingHooks()``
    is the paper's recipe.

    Attributes:
        name: the study's name, saved as config.json's ``"study"``; a run
            resumes only under the same.
        transform: None, or a batch transform (:class:`sampling.PatchDataset`).
        input_loss: None, or ``input_loss(x, y, y_pred) -> (B,)`` in place of
            the MAE (:meth:`model.EPIORM.compute_loss`); needed for sources
            of kind ``none``.
        settings: the study's settings (JSON), saved by :func:`train` as
            ``"study_settings"``; a resume under others is refused.
    """

    name: str = ""
    transform: Callable | None = None
    input_loss: Callable | None = None
    settings: dict = dataclasses.field(default_factory=dict)


def epoch_segments(step: int, total: int, steps_per_epoch: int) -> list:
    """[(first_epoch, epochs, steps_per_epoch)] of the ``model.fit`` calls from
    ``step`` to ``total`` (``fit`` runs whole epochs of one length, so a
    mid-epoch resume or a ragged total needs several)."""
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
    """(``cfg`` in the view order of ``cfg.init_weights``, the loaded model):
    weights expect the order they were trained in, so the default order
    yields to the file's.

    Raises:
        TrainConfigError: another architecture than the file's (before the
            cache is built), or a non-default order that differs from the file's.
        WeightsError: the file cannot be loaded.
    """
    from .config import TRAINING_ORDER
    from .weights import load_model_file

    source = load_model_file(cfg.init_weights)
    differ = [f"{f.name} {getattr(source.model_config, f.name)} (the run: "
              f"{getattr(cfg.model, f.name)})" for f in dataclasses.fields(ModelConfig)
              if f.name not in ("input_y_order", "aux_heads")     # aux heads are not copied
              and getattr(source.model_config, f.name) != getattr(cfg.model, f.name)]
    if differ:
        raise TrainConfigError(f"--init-weights {cfg.init_weights} is another network: "
                               f"{', '.join(differ)}; train with the file's architecture")
    order = source.model_config.input_y_order
    if cfg.model.input_y_order != order:
        if cfg.model.input_y_order != TRAINING_ORDER:
            raise TrainConfigError(
                f"--init-weights {cfg.init_weights} expects input_y {order}, but the run asks "
                f"for {cfg.model.input_y_order}; drop --input-y-order to train in the file's order")
        log(f"--init-weights {cfg.init_weights}: input_y {order}, the file's order, for the "
            "patches of this run and the models it saves")
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, input_y_order=order))
    return cfg, source


def _copy_weights(model: keras.Model, source: keras.Model, path, log=print) -> None:
    """``source``'s weights into ``model`` by layer name, saying how many."""
    from .weights import WeightsError

    layers = values = 0
    for layer in model.layers:
        if layer.weights:
            try:
                layer.set_weights(source.get_layer(layer.name).get_weights())
            except ValueError as exc:
                raise WeightsError(f"{path}: layer {layer.name} does not fit: {exc}") from None
            layers += 1
            values += sum(int(np.prod(w.shape)) for w in layer.weights)
    log(f"--init-weights {path}: loaded all {layers} weighted layers ({values:,} values, BN "
        "statistics included)")


def train(cfg: TrainConfig, resume: bool = False, log=print, overwrite: bool = False,
          callbacks=(), verbose="auto", hooks: TrainingHooks = TrainingHooks()) -> dict:
    """Run (or resume) training with ``model.fit``.

    Args:
        cfg: :class:`TrainConfig`; its precision is the model's dtype policy,
            its backend must be the one Keras runs on.
        resume: continue from the newest complete checkpoint (step, optimizer
            state, batch stream); a new ``cfg.lr`` applies from there.
        log: where progress lines go.
        overwrite: delete the run in ``cfg.run_dir`` (not its cache) first.
        callbacks: more ``keras.callbacks.Callback`` s, run after ours (they
            see ``val_*``, ``step``, ``seconds``, ``lr``).
        verbose: 0: lines only (a line a minute, one per epoch); 1: a progress
            bar per epoch; "auto": the bar on a terminal.
        hooks: a study's :class:`TrainingHooks`.

    Returns:
        ``{"step", "best_badpix", "interrupted", "run_id", "history"}``
        (``history``: the epoch logs of this call, oldest first).

    Raises:
        RunFolderError: the folder holds a run and neither or both of
            ``resume`` and ``overwrite`` are set, or checkpoints without config.json.
        TrainConfigError: another backend, a monitor that names no source, an
            unlabelled source without an input loss, or a resume that changes
            the architecture, data or study, or asks for fewer steps.
        LockError: another process is training in ``cfg.run_dir``.
        CacheError: see :func:`cache.ensure_cache`.
    """
    cfg, scenes = _check_request(cfg, resume, overwrite, hooks, log)
    run_dir = Path(cfg.run_dir)
    with contextlib.ExitStack() as held:
        try:
            held.enter_context(locks.exclusive(run_dir / LOCK_FILE, f"run folder {run_dir}", log))
        except LockError:
            raise
        except OSError as exc:
            raise RunFolderError(f"{run_dir}: cannot write there ({exc.strerror or exc})") from None
        _prepare_folder(cfg, resume, overwrite, hooks, log)
        point = _resume_point(cfg, log) if resume else None
        source = None
        if point is None and cfg.init_weights:
            cfg, source = initial_weights(cfg, log)
        data = _load_data(cfg, scenes, log)
        if point is not None:
            model, state = _resumed_model(cfg, point, hooks, log)
        else:
            if resume:
                log(f"--resume: {run_dir} holds no run yet, starting fresh")
            model, state = _new_model(cfg, source, hooks, log)
        record = RunRecord(cfg, state.run_id, hooks.name or "", hooks.settings or {})
        write_atomic(run_dir / "config.json", json.dumps(record.to_dict(), indent=2).encode())
        truncate_log(run_dir / "log.csv", state.epochs_done)
        bar = verbose == 1 or (verbose == "auto" and sys.stdout.isatty())
        checkpoint, ours = _callbacks(cfg, state, data, log, bar)
        return _fit(cfg, model, state, data, checkpoint, ours + list(callbacks), hooks)


def _check_request(cfg: TrainConfig, resume: bool, overwrite: bool,
                   hooks: TrainingHooks, log=print) -> tuple[TrainConfig, dict]:
    """(``cfg`` with the running backend and its precision resolved,
    :func:`sources.training_scenes`), once every check that needs no model and
    no cache has passed."""
    running = keras.backend.backend()
    if cfg.backend not in (None, plan.AUTO, running):
        raise TrainConfigError(f"TrainConfig.backend is {cfg.backend!r} but Keras runs on "
                               f"{running!r}; the backend is chosen before Keras is imported "
                               "(KERAS_BACKEND, or train.py --backend)")
    if resume and overwrite:
        raise RunFolderError(f"{cfg.run_dir}: --resume and --overwrite exclude each other")
    scenes = training_scenes(cfg.data)
    for labels in teacher.teacher_maps(cfg.data).values():
        log(f"training scene {labels.scene.name}: {labels.provenance}")
    _, val_names = source_names(cfg.data, scenes)
    unlabelled = [p.name for p, kind in scenes.items() if kind is SourceKind.NONE]
    if unlabelled and hooks.input_loss is None:
        raise TrainConfigError(f"training scenes {unlabelled} have no GT, and the MAE needs "
                               "labels: give them a GT, or train them through a study with an "
                               "input loss (TrainingHooks.input_loss)")
    if cfg.monitor not in monitor_choices(val_names):
        raise TrainConfigError(f"TrainConfig.monitor {cfg.monitor!r} is not a validation score of "
                               f"this run; choose from {monitor_choices(val_names)}")
    if cfg.plan is None or cfg.execution.backend != running:
        steps_left = cfg.steps - (newest_step(cfg.run_dir) if resume else 0)
        chosen = plan.training_plan(cfg.precision, cfg.backend or plan.AUTO, cfg.jit_compile,
                                    steps_left, cfg.distribute)
        for line in chosen.lines():
            log(line)
        cfg = dataclasses.replace(cfg, plan=chosen.to_dict())
    return cfg, scenes


def _prepare_folder(cfg: TrainConfig, resume: bool, overwrite: bool, hooks: TrainingHooks,
                    log) -> None:
    """Refuse what the folder cannot do, clear it under ``overwrite``, remove
    a killed run's temporary files (the lock is held)."""
    run_dir = Path(cfg.run_dir)
    if resume:
        _check_resume(run_dir, cfg, hooks)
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
    remove_stale_temps(run_dir)


def _check_resume(run_dir: Path, cfg: TrainConfig, hooks: TrainingHooks) -> None:
    """Refuse a resume without config.json, or one that changes the model,
    the data or the study (:func:`train`'s Raises)."""
    record = read_run_record(run_dir)
    if record is None:
        if checkpoints_by_step(run_dir):
            raise RunFolderError(f"{run_dir}: holds checkpoints but no config.json, so the run's "
                                 "settings are unknown; restore config.json, or pass --overwrite "
                                 "to delete the run and start again")
        return
    saved = record.config
    changed = [f"model.{f.name}" for f in dataclasses.fields(ModelConfig)
               if getattr(saved.model, f.name) != getattr(cfg.model, f.name)]
    changed += [f"data.{f.name}" for f in dataclasses.fields(CacheSettings)
                if f.name != "data_dir" and getattr(saved.data, f.name) != getattr(cfg.data, f.name)]
    if changed:
        raise TrainConfigError(f"{run_dir}: a resumed run keeps its architecture and training "
                               f"data; these differ from its config.json: {', '.join(changed)} "
                               "(start a new run with --run-dir, or --overwrite)")
    study = record.study
    if study != hooks.name:
        made = f"the study {study!r}" if study else "the paper's recipe (train.py)"
        asked = f"the study {hooks.name!r}" if hooks.name else "train.py"
        raise TrainConfigError(f"{run_dir}: the run was made with {made}; resume it with the "
                               f"same command, not {asked}")
    settings = record.study_settings
    if settings != (hooks.settings or {}):
        raise TrainConfigError(f"{run_dir}: the run was made with the study settings "
                               f"{json.dumps(settings, sort_keys=True)}; it resumes with the "
                               f"same, not {json.dumps(hooks.settings, sort_keys=True)}")


def _resume_point(cfg: TrainConfig, log):
    """The newest complete checkpoint ``(path, state, model)``, checked
    against ``cfg``, or None when the folder holds no run."""
    run_dir = Path(cfg.run_dir)
    policy = plan.dtype_policy_name(cfg.execution.precision)
    with distribution_scope(cfg.distribute):
        point = resume_point(run_dir, log)
    if point is None:
        return None
    _, state, model = point
    if model.policy != policy:
        raise TrainConfigError(f"{run_dir}: the run's checkpoints compute in {model.policy}; "
                               f"resume it with the precision it was trained in, not "
                               f"{cfg.execution.precision}")
    if cfg.steps < state.step:
        raise TrainConfigError(f"{run_dir}: the run's checkpoint is at step {state.step}; "
                               f"--steps {cfg.steps} would train nothing (give more steps)")
    if model.model_config != cfg.model:
        raise TrainConfigError(f"{run_dir}: the checkpoint's model ({model.model_config}) "
                               f"is not the one config.json describes ({cfg.model})")
    return point


def _load_data(cfg: TrainConfig, scenes: dict, log):
    """(the run's :class:`cache.Cache`, built when missing or stale, its fixed
    validation pixels); ``scenes``: :func:`sources.training_scenes`."""
    cache_path = Path(cfg.cache) if cfg.cache else Path(cfg.run_dir) / "cache.h5"
    expected = cache_lib.fingerprint(cfg.data, scenes)    # reads every source file: once
    cache_lib.ensure_cache(cache_path, cfg.data, log, expected, scenes)
    data = cache_lib.load_cache(cache_path, cfg.model.input_y_order, expected)
    picks = validation_pixels(data.val, cfg.val_pixels, hci.EVAL_BORDER, cfg.seed)
    return data, picks


def _jit_compile(cfg: TrainConfig, log) -> bool:
    """The plan's ``jit_compile``, said when it compiles under torch."""
    setting = cfg.execution.jit_compile
    if setting and cfg.execution.backend == "torch":
        log("torch.compile: its first step compiles for several minutes")
        # Keras' dtype lattice is a pure lru_cache'd function: Dynamo's notice
        # about tracing through it is noise, once per call site.
        warnings.filterwarnings("ignore", message=r"Dynamo detected a call to a "
                                r"`functools\.lru_cache`-wrapped function at 'dtypes\.py")
    return setting


def distribution_scope(distribute: bool):
    """With ``distribute``, MirroredStrategy (TensorFlow) or DataParallel
    (JAX) over all local devices; else nothing.

    Raises:
        RuntimeSettingError: ``distribute`` under another backend.
    """
    import keras

    if not distribute:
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
    raise RuntimeSettingError(f"TrainConfig.distribute supports the tensorflow and jax backends, "
                           f"not {backend}")


def _new_model(cfg: TrainConfig, source, hooks: TrainingHooks, log=print):
    """A compiled model (the file's weights when ``source``) and a fresh run state."""
    keras.utils.set_random_seed(cfg.seed)
    with distribution_scope(cfg.distribute):
        model = build_model(cfg.model, batch_norm="frozen" if cfg.freeze_bn else "layer",
                            dtype=plan.dtype_policy_name(cfg.execution.precision))
        if source is not None:
            _copy_weights(model, source, cfg.init_weights, log)
        compile_model(model, learning_rate_of(cfg), hooks.input_loss, _jit_compile(cfg, log))
    state = RunState(run_id=uuid.uuid4().hex[:12])
    return model, state


def _resumed_model(cfg: TrainConfig, point, hooks: TrainingHooks, log):
    """The checkpoint's model and state, set up to continue under ``cfg``:
    the input loss attached again and the learning rate of ``cfg`` from the
    resumed step on."""
    ckpt, state, model = point
    log(f"resuming from {ckpt.name} (step {state.step})")
    saved = read_run_config(cfg.run_dir)
    before = saved and (saved.execution.backend if saved.plan else saved.backend)
    if before not in (None, plan.AUTO, cfg.execution.backend):
        # A .keras checkpoint (weights and optimizer state) is backend-neutral.
        log(f"--resume: the run was trained on {before}; it continues on "
            f"{cfg.execution.backend}")
    model.input_loss = hooks.input_loss
    model.jit_compile = _jit_compile(cfg, log)   # the checkpoint holds its own process's
    trained_lr = learning_rate(model)
    # A schedule serialises as a dict in the optimizer's config, a constant as a float.
    scheduled = isinstance(model.optimizer.get_config()["learning_rate"], dict)
    if cfg.lr_schedule == "cosine":
        # Rebuilt from cfg, so a changed --steps/--lr/--lr-final takes effect;
        # the optimizer's iteration count carries the position.
        model.optimizer.learning_rate = learning_rate_of(cfg)
        if not math.isclose(trained_lr, learning_rate(model), rel_tol=1e-6):
            log(f"learning rate {trained_lr:g} -> {learning_rate(model):g} (cosine schedule) "
                f"from step {state.step}")
    elif scheduled:
        raise TrainConfigError(f"{cfg.run_dir}: the run was made with a learning-rate schedule; "
                               "it resumes with --lr-schedule cosine")
    elif not math.isclose(trained_lr, cfg.lr, rel_tol=1e-6):
        # A step decay by hand: the optimizer's accumulators are kept.
        model.optimizer.learning_rate = cfg.lr
        log(f"learning rate {trained_lr:g} -> {cfg.lr:g} from step {state.step}")
    return model, state


def _callbacks(cfg: TrainConfig, state: RunState, data, log, bar: bool):
    """This module's callbacks, in the order they must run: precise BN,
    validation, the checkpoint, the logs."""
    cache, picks = data
    run_dir = Path(cfg.run_dir)
    checkpoint = RunCheckpoint(run_dir, state, cfg.checkpoint_every, log, cfg.monitor)
    ours = []
    if cfg.bn_batches and not cfg.freeze_bn:
        ours.append(PreciseBatchNorm(cache.train, cfg.bn_batches, cfg.batch_size, cfg.seed))
    ours += [HCIValidation(picks, log), checkpoint,
             EpochLine(-(-cfg.steps // cfg.steps_per_epoch), cfg.steps, cfg.steps_per_epoch,
                       cfg.monitor, state, log, bar=bar),
             keras.callbacks.CSVLogger(str(run_dir / "log.csv"), append=True),
             ProgressPlot(run_dir / "log.csv", run_dir / "progress.png", cfg.monitor),
             keras.callbacks.TerminateOnNaN(), StopOnSignal(checkpoint, log)]
    return checkpoint, ours


def _fit(cfg: TrainConfig, model, state: RunState, data, checkpoint, callbacks,
         hooks: TrainingHooks) -> dict:
    """``model.fit`` over the run's remaining steps (:func:`epoch_segments`)."""
    cache, _ = data
    history, interrupted = [], False
    try:
        for first_epoch, epochs, steps in epoch_segments(state.step, cfg.steps,
                                                         cfg.steps_per_epoch):
            batches = PatchDataset(cache.train, cfg.batch_size, epochs * steps, cfg.seed,
                                   state.step, TRAIN_STREAM, transform=hooks.transform)
            fitted = model.fit(batches, epochs=first_epoch + epochs, initial_epoch=first_epoch,
                               steps_per_epoch=steps, shuffle=False, verbose=0,
                               callbacks=callbacks)
            history += [{k: v[i] for k, v in fitted.history.items()}
                        for i in range(len(fitted.epoch))]
            if model.stop_training:          # TerminateOnNaN (or a user's callback)
                break
    except TrainingInterrupted:
        interrupted = True
    return {"step": state.step, "best_badpix": state.best, "interrupted": interrupted,
            "run_id": state.run_id, "history": history}
