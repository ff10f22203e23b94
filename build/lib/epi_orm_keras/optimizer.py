"""The optimizer of the paper's recipe (Sec. 4.1: RMSprop, lr 1e-4, the MAE
loss) and the options kept beside it: a warm-up + cosine schedule (Keras'
``CosineDecay``) and an exponential moving average of the weights (Keras'
``use_ema``).
"""

from __future__ import annotations

import keras

from .config import TrainConfig, TrainConfigError


def learning_rate_of(cfg: "TrainConfig"):
    """The optimizer's ``learning_rate`` for ``cfg``: a float (constant, the
    paper's, Sec. 4.1) or Keras' ``CosineDecay`` with a linear warm-up from 0
    to ``cfg.lr`` over ``cfg.lr_warmup`` steps, then a cosine decay to
    ``cfg.lr_final`` at the run's last step (``cfg.steps``), constant after it.

    Why the schedule (a deviation, for fine-tuning): the warm-up keeps a fresh
    RMSprop (whose first updates are ~3x the rate in size, its accumulator
    starting at zero) from jolting trained weights, and the decay anneals at
    the end of a run of known length. The step is the optimizer's iteration
    count, which a resumed run restores.

    Raises:
        TrainConfigError: a warm-up as long as the run.
    """
    if cfg.lr_schedule == "constant":
        return cfg.lr
    if cfg.lr_warmup >= cfg.steps:
        raise TrainConfigError(f"TrainConfig.lr_warmup ({cfg.lr_warmup}) must be below the run's "
                               f"steps ({cfg.steps})")
    decay = dict(decay_steps=cfg.steps - cfg.lr_warmup, alpha=cfg.lr_final / cfg.lr)
    if cfg.lr_warmup:
        return keras.optimizers.schedules.CosineDecay(0.0, warmup_target=cfg.lr,
                                                      warmup_steps=cfg.lr_warmup, **decay)
    return keras.optimizers.schedules.CosineDecay(cfg.lr, **decay)


def compile_model(model: keras.Model, lr, ema_momentum: float = 0.0,
                  input_loss=None) -> None:
    """RMSprop(lr) with the MAE loss, as the original.

    Args:
        lr: a float or a ``keras.optimizers.schedules.LearningRateSchedule``.
        ema_momentum: > 0: the optimizer keeps an exponential moving average
            of the weights (Keras' ``use_ema``), which
            ``keras.callbacks.SwapEMAWeights`` puts in the model for
            validation and saving.
        input_loss: a loss of the inputs (:attr:`model.EPIORM.input_loss`,
            through ``compute_loss``) in place of the MAE, or None.
    """
    model.input_loss = input_loss
    ema = {"use_ema": True, "ema_momentum": ema_momentum} if ema_momentum else {}
    model.compile(optimizer=keras.optimizers.RMSprop(learning_rate=lr, **ema),
                  loss=None if input_loss is not None else "mae")
    # Create RMSprop's accumulators now: created inside the first traced step,
    # they make TensorFlow trace the training step a second time (seconds per run).
    model.optimizer.build(model.trainable_variables)
