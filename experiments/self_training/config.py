"""The self-training study's settings (Keras-free, so that its CLIs parse
their flags before the backend starts): pseudo-labelling and test-time
adaptation."""

from __future__ import annotations

import dataclasses

from epi_orm_keras import runtime
from epi_orm_keras.presets import BUNDLED_PRESET
from epi_orm_keras.hci import NO_GT_SCENES


@dataclasses.dataclass(frozen=True)
class PseudoLabelConfig:
    """Settings of one pseudo-labelling run: the flags of
    ``python -m experiments.self_training.pseudo_labels``, each field described
    by its help text. ``scenes`` defaults to the no-GT scenes only when no
    ``--lf-dirs`` is given (:func:`main`)."""

    out: str = dataclasses.field(default="runs/pseudo", metadata={
        "help": "output folder (one scene folder each; give them to train.py --extra-scenes OUT/*)"})
    weights: str = dataclasses.field(default=BUNDLED_PRESET, metadata={
        "help": "teacher weights (a preset, .keras or the authors' Keras-2 .hdf5)"})
    scenes: tuple = dataclasses.field(default=NO_GT_SCENES, metadata={
        "help": "scene names under --data-dir (never test scenes); the default only when no "
                "--lf-dirs is given", "nargs": "*"})
    lf_dirs: tuple = dataclasses.field(default=(), metadata={
        "help": "light-field folders to label (HCI layout or NNNN_RR_CC.png captures)",
        "nargs": "*"})
    data_dir: str | None = dataclasses.field(default=None, metadata={
        "help": "HCI root ($EPI_ORM_DATA when not given)", "type": str})
    # The rule and its measurement: NOTES.md, "The threshold" (never cotton).
    threshold: float = dataclasses.field(default=0.12, metadata={
        "help": "largest spread (max - min, px) of the 8 symmetric predictions that is "
                "labelled", "positive": True})
    stride: int = dataclasses.field(default=1, metadata={
        "help": "label every STRIDE-th pixel along both axes", "min": 1, "max": 512})
    batch_size: int = dataclasses.field(default=512, metadata={"help": "model batch", "min": 1,
                                                               "max": 65536})
    precision: str = dataclasses.field(default="fp32", metadata={
        "help": "teacher compute precision (auto: bf16 where native)",
        "choices": runtime.PRECISIONS})


MAX_STEPS = 20_000
"""The most adaptation steps one scene may take (about 2 hours at batch 64 on
two CPU cores): a larger --adapt is refused before any work."""


@dataclasses.dataclass(frozen=True)
class AdaptSettings:
    """Test-time adaptation settings.

    Attributes:
        steps: fine-tuning steps (0: none).
        threshold: pseudo-label spread threshold (px), as for training.
        stride: label every ``stride``-th pixel.
        lr: RMSprop learning rate.
        batch_size: fine-tuning batch.
        seed: seed of the batch stream.
    """

    steps: int = 0
    threshold: float = PseudoLabelConfig.threshold
    stride: int = 3
    lr: float = 1e-5
    batch_size: int = 64
    seed: int = 0
