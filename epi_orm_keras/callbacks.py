"""The Keras callbacks of a training run (paper Sec. 4.1's loop, with this
project's run folder): the step count, checkpoints, ``best.keras`` /
``last.keras`` and the divergence stop (:class:`RunCheckpoint`), a clean stop
on SIGTERM/SIGINT (:class:`StopOnSignal`) and ``progress.png``
(:class:`ProgressPlot`). The run folder's layout is :mod:`epi_orm_keras.run_folder`'s;
validation and precise BN are :mod:`epi_orm_keras.validation`'s.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import time
from pathlib import Path

import keras

from .formats import atomic_path, write_atomic
from .config import MONITOR
from .metrics import finite
from .progress import PROGRESS_EVERY_S, duration
from .run_folder import (RunState, TrainingInterrupted, learning_rate, model_bytes, read_log,
                         save_checkpoint, save_model_atomic)

DIVERGENCE_FACTOR = 10.0
"""A running epoch loss above this multiple of the run's lowest epoch loss is
divergence: the run stops without saving, so the last good checkpoints stay."""

def plot_progress(rows: list, path: Path, monitor: str = MONITOR) -> None:
    """PNG of training loss and the monitored validation score (the one that
    picks ``best.keras``) by training step (rows of log.csv; by epoch where
    a row has no step)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_step = all(r.get("step") not in (None, "", "NA") for r in rows)
    xs = [int(r["step"]) if by_step else int(r["epoch"]) + 1 for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.5))
    ax1.plot(xs, [float(r["loss"]) for r in rows], "o-", label="train MAE")
    ax1.plot(xs, [float(r["val_mae"]) for r in rows], "s-", label="val MAE")
    ax1.set_ylabel("MAE (px)")
    ax1.legend()
    scores = [float(r[monitor]) for r in rows]
    ax2.plot(xs, scores, "o-", color="C3")
    best = scores.index(min(scores))
    ax2.plot([xs[best]], [scores[best]], "*", color="k", markersize=12, label="best.keras")
    ax2.legend()
    ax2.set_ylabel("%")
    ax2.set_title(monitor, fontsize="medium")
    for ax in (ax1, ax2):
        ax.set_xlabel("step" if by_step else "epoch")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)


class RunCheckpoint(keras.callbacks.Callback):
    """The run folder's state: step counting, a checkpoint every
    ``checkpoint_every`` steps and at each epoch end, ``best.keras`` (lowest
    ``monitor``) and ``last.keras``; adds ``step``, ``seconds`` and ``lr``
    to the epoch logs and makes ``loss`` the mean over the whole epoch when the
    epoch began before a resume. Must come after :class:`HCIValidation`.

    Args:
        run_dir: the run folder.
        state: the run's :class:`run_folder.RunState`, updated in place.
        checkpoint_every: steps between mid-epoch checkpoints.
    """

    def __init__(self, run_dir: Path, state: RunState, checkpoint_every: int, log=print,
                 monitor: str = MONITOR):
        super().__init__()
        self.run_dir, self.state, self.every, self.log = Path(run_dir), state, checkpoint_every, log
        self.monitor = monitor
        self._segment_start = self._started = None
        self.saved_step = None
        self.diverged = False

    def on_train_begin(self, logs=None):
        self._started = time.perf_counter() - self.state.elapsed

    def on_epoch_begin(self, epoch, logs=None):
        self._segment_start = self.state.step
        self._epoch = epoch

    def _running_loss(self, logs) -> tuple[float, int]:
        """(sum, count) of the batch losses of the current epoch so far."""
        seen = self.state.step - self._segment_start
        mean = float(logs.get("loss", 0.0)) if logs else 0.0
        return (self.state.epoch_loss_sum + mean * seen,
                self.state.epoch_loss_count + seen)

    def _diverged(self, loss) -> bool:
        """Stop the run (no save) when ``loss`` is far above the run's lowest epoch loss."""
        lowest = self.state.lowest_loss
        if self.diverged:
            return True
        if lowest is None or loss <= DIVERGENCE_FACTOR * lowest:
            return False
        self.diverged = True
        self.log(f"step {self.state.step}: loss {loss:.4g} is over {DIVERGENCE_FACTOR:g}x the "
                 f"run's lowest epoch loss ({lowest:.4g}): diverged; stopping without saving "
                 "(lower --lr and --resume from the last checkpoint)")
        self.model.stop_training = True
        return True

    def on_train_batch_end(self, batch, logs=None):
        self.state.step += 1
        if not finite((logs or {}).get("loss")):
            return
        last_of_epoch = batch + 1 == self.params.get("steps")
        if last_of_epoch:
            total, count = self._running_loss(logs)
            if not self._diverged(total / max(count, 1)):
                self.save_boundary(logs)
        elif self.state.step % self.every == 0:
            if not self._diverged(float(logs["loss"])):
                self.save(logs)

    def save_boundary(self, logs=None) -> None:
        """Checkpoint the epoch's last step as a finished epoch before its
        validation (minutes on the full network), so that a stop during that
        work resumes at the next epoch (:class:`StopOnSignal`)."""
        state = dataclasses.replace(self.state, epochs_done=self._epoch + 1, epoch_loss_sum=0.0,
                                    epoch_loss_count=0,
                                    elapsed=time.perf_counter() - self._started)
        save_checkpoint(self.run_dir, self.model, state)
        self.saved_step = self.state.step

    def save(self, logs=None) -> None:
        """Checkpoint now (mid-epoch: with the epoch's running loss)."""
        if self.saved_step == self.state.step:
            return
        total, count = self._running_loss(logs)
        state = dataclasses.replace(self.state, epoch_loss_sum=total, epoch_loss_count=count,
                                    elapsed=time.perf_counter() - self._started)
        save_checkpoint(self.run_dir, self.model, state)
        self.saved_step = self.state.step

    def on_epoch_end(self, epoch, logs=None):
        logs = logs if logs is not None else {}
        if not finite(logs.get("loss")):
            self.log(f"epoch {epoch + 1}: loss {logs.get('loss')}: not saved")
            return
        total, count = self._running_loss(logs)
        if self._diverged(total / max(count, 1)):
            return
        lowest = min(total / max(count, 1), self.state.lowest_loss or math.inf)
        self.state.epochs_done, self.state.epoch_loss_sum, self.state.epoch_loss_count = \
            epoch + 1, 0.0, 0
        self.state.elapsed = time.perf_counter() - self._started
        self.state.lowest_loss = lowest
        logs.update(loss=total / max(count, 1), step=self.state.step,
                    seconds=round(self.state.elapsed, 1), lr=learning_rate(self.model))
        score = logs.get(self.monitor)
        # One serialisation serves best.keras, last.keras and the checkpoint (each
        # save walks every layer: most of an epoch end's time on small models).
        # best.keras is written before the checkpoint that records its score.
        payload = model_bytes(self.model, self.run_dir)
        if score is not None and (self.state.best is None or score < self.state.best):
            self.state.best = float(score)
            write_atomic(self.run_dir / "best.keras", payload)
        write_atomic(self.run_dir / "last.keras", payload)
        save_checkpoint(self.run_dir, self.model, self.state, payload)
        self.saved_step = self.state.step


class StopOnSignal(keras.callbacks.Callback):
    """SIGTERM or SIGINT stops the run with :class:`TrainingInterrupted`: after
    the current step, checkpointed; during the epoch-end work at once (its
    last step is checkpointed already). A second SIGINT raises
    KeyboardInterrupt. Installed for the duration of ``fit``."""

    def __init__(self, checkpoint: RunCheckpoint, log=print):
        super().__init__()
        self.checkpoint, self.log = checkpoint, log
        self.received = None
        self._previous = {}
        self._epoch_end = False

    def _handle(self, signum, frame):
        if self.received is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.received = signum
        if self._epoch_end:
            step = self.checkpoint.state.step
            self.log(f"\n{signal.Signals(signum).name} during the epoch-end validation: "
                     f"stopping; the checkpoint of step {step} resumes at the next epoch")
            self.on_train_end()
            raise TrainingInterrupted(step)

    def on_epoch_end(self, epoch, logs=None):
        self._epoch_end = False        # the last callback: the epoch-end work is done

    def on_train_begin(self, logs=None):
        for signum in (signal.SIGTERM, signal.SIGINT):
            self._previous[signum] = signal.signal(signum, self._handle)

    def on_train_end(self, logs=None):
        self._epoch_end = False
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}

    def on_train_batch_end(self, batch, logs=None):
        if self.received is not None:
            self.log(f"\n{signal.Signals(self.received).name} at step "
                     f"{self.checkpoint.state.step}: saving a checkpoint")
            self.checkpoint.save(logs)
            save_model_atomic(self.model, self.checkpoint.run_dir / "last.keras")
            self.on_train_end()
            raise TrainingInterrupted(self.checkpoint.state.step)
        self._epoch_end = batch + 1 == self.params.get("steps")


class ProgressPlot(keras.callbacks.Callback):
    """After each epoch, ``progress.png`` from log.csv (after CSVLogger)."""

    def __init__(self, log_path: Path, png_path: Path, monitor: str = MONITOR):
        super().__init__()
        self.log_path, self.png_path, self.monitor = Path(log_path), Path(png_path), monitor

    def on_epoch_end(self, epoch, logs=None):
        rows = [r for r in read_log(self.log_path)
                if r.get(self.monitor) not in (None, "", "NA") and r.get("val_mae") not in
                (None, "", "NA")]
        if rows:
            plot_progress(rows, self.png_path, self.monitor)


class EpochLine(keras.callbacks.Callback):
    """The run's one progress report, counted in the run's epochs (``model.fit``
    runs silent): on a terminal (``bar``) a Keras progress bar per epoch,
    redirected a line at least every :data:`PROGRESS_EVERY_S`; once after the
    first :attr:`RATE_AFTER` steps of this process its measured rate and the
    time left; a line per epoch. Time left is this process's step rate plus,
    per epoch left, the last epoch end's validation time. Reads
    ``state.step`` after :class:`RunCheckpoint` counts it."""

    RATE_AFTER = 20
    """Steps after which the rate is measured (the first ones include tracing)."""

    def __init__(self, epochs: int, steps: int, steps_per_epoch: int, monitor: str,
                 state: RunState, log=print, bar: bool = False):
        super().__init__()
        self.epochs, self.steps, self.steps_per_epoch = epochs, steps, steps_per_epoch
        self.monitor, self.state, self.log, self.bar = monitor, state, log, bar
        self._progbar = self._last_end = self._last_line = None
        self._timed_s, self._timed_steps, self._epoch_end_s = 0.0, 0, 0.0
        self._rate_said = False

    def _left(self, step: int) -> float | None:
        """Seconds left: the steps at this process's rate plus the epoch ends."""
        if not self._timed_steps:
            return None
        epochs_left = -(-(self.steps - step) // self.steps_per_epoch)
        rate = self._timed_steps / max(self._timed_s, 1e-9)
        return (self.steps - step) / rate + epochs_left * self._epoch_end_s

    def on_epoch_begin(self, epoch, logs=None):
        if self._last_end is not None:       # validation, precise BN and the checkpoint
            self._epoch_end_s = time.perf_counter() - self._last_end
        self._last_end = None
        self._epoch_first = self.state.step
        if self.bar:
            self.log(f"epoch {epoch + 1}/{self.epochs}")
            size = min(self.steps_per_epoch, self.steps - self._epoch_first)
            self._progbar = keras.utils.Progbar(size, stateful_metrics=["loss"])

    def on_train_batch_end(self, batch, logs=None):
        now, step = time.perf_counter(), self.state.step
        if self._last_end is not None:       # the first step of each fit traces
            self._timed_s += now - self._last_end
            self._timed_steps += 1
        self._last_end = now
        if self._progbar is not None:
            loss = (logs or {}).get("loss")
            self._progbar.update(step - self._epoch_first,
                                 [("loss", float(loss))] if finite(loss) else None)
        if not self._rate_said and self._timed_steps >= self.RATE_AFTER:
            self._rate_said = True
            self.log(("\n" if self.bar else "")
                     + f"training: {self._timed_steps / self._timed_s:.2f} steps/s measured "
                     f"over {self._timed_steps} steps of this process; {self.steps - step:,} "
                     f"steps left: about {duration(self._left(step))} (plus validation at each "
                     "epoch end)")
            self._last_line = now
        elif not self.bar and self._rate_said and now - self._last_line >= PROGRESS_EVERY_S:
            self.log(f"step {step}/{self.steps}  left ~{duration(self._left(step))}")
            self._last_line = now

    def on_epoch_end(self, epoch, logs=None):
        logs = logs or {}
        if not finite(logs.get("loss")) or self.monitor not in logs:
            return
        step = self.state.step
        left = self._left(step)
        self.log(f"epoch {epoch + 1}/{self.epochs}  step {step}/{self.steps}  "
                 f"loss {logs['loss']:.4f}  {self.monitor} {logs[self.monitor]:.2f}"
                 + (f"  elapsed {duration(logs['seconds'])}" if "seconds" in logs else "")
                 + (f"  left ~{duration(left)}" if left is not None and step < self.steps
                    else ""))
