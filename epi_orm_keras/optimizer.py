"""The paper's optimizer (Sec. 4.1: RMSprop, lr 1e-4, MAE) and the option
beside it: a warm-up and cosine schedule.
"""

from __future__ import annotations

import keras

from .config import TrainConfig, TrainConfigError


def learning_rate_of(cfg: "TrainConfig"):
    """``cfg.lr`` (the paper's constant), or Keras' ``CosineDecay``: a linear
    warm-up over ``cfg.lr_warmup`` steps, then cosine to ``cfg.lr_final`` at
    ``cfg.steps``. Why (fine-tuning): a fresh RMSprop's first updates are ~3x
    the rate and would jolt trained weights.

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


def compile_model(model: keras.Model, lr, input_loss=None, jit_compile="auto") -> None:
    """RMSprop(``lr``, a float or a schedule) with the MAE, as the original;
    ``input_loss`` replaces the MAE (:attr:`model.EPIORM.input_loss`); ``jit_compile`` is
    ``model.compile``'s (True: XLA, ``torch.compile`` or ``jax.jit``)."""
    model.input_loss = input_loss
    model.compile(optimizer=keras.optimizers.RMSprop(learning_rate=lr),
                  loss=None if input_loss is not None else "mae", jit_compile=jit_compile)
    # Create RMSprop's accumulators now: created inside the first traced step,
    # they make TensorFlow trace the training step a second time (seconds per run).
    model.optimizer.build(model.trainable_variables)
