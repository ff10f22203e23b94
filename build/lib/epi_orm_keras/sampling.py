"""Training batches from the patch cache, as the original's training generator
draws them (paper Sec. 4.1), and the seeded ``keras.utils.PyDataset`` that
feeds ``model.fit``.

One batch: for each sample a scene uniformly at random, a refocus level
uniformly, and a centre (y, x) uniform in [m, H - m) x [m, W - m) with m the
patch margin (14), or within the scene's ``centre_rows`` when part of it is
held out for validation, or uniform over the labelled pixels of a partial GT
(so that no NaN label reaches the loss); the patch pair is cut by
:func:`epi.cut_patch_pairs` (the one cutter of training, validation and
inference) and labelled with the level's ``gt - alpha``.

A study changes the batches from above through one seam,
``PatchDataset(transform=...)``: a function of the patch pair and the
batch's own generator (the symmetric augmentation study's).

Batch ``k`` of a run is a pure function of ``(stream, seed, k)``: its generator
is ``np.random.default_rng([stream, seed, k])``. So a resumed run continues
the same sample stream from any step without saving generator state, and the
order in which a prefetching pipeline computes batches does not matter.
"""

from __future__ import annotations

import keras
import numpy as np

from . import epi

TRAIN_STREAM = 0
"""Stream id of the training batches."""

BN_STREAM = 1
"""Stream id of the batches that recompute BN statistics (precise BN)."""


def draw_indices(scenes: list, rng: np.random.Generator, batch_size: int):
    """Random (scene, level, y, x) indices of one batch.

    Args:
        scenes: ``cache.load_cache(...).train``: per scene, its list of
            :class:`~epi_orm_keras.cache.CachedSource` levels.
        rng: the batch's generator.
        batch_size: B.

    Returns:
        (scene_ids, level_ids, ys, xs), each int64 (B,).
    """
    scene_ids = rng.integers(len(scenes), size=batch_size)
    level_ids = np.empty(batch_size, dtype=np.int64)
    ys = np.empty(batch_size, dtype=np.int64)
    xs = np.empty(batch_size, dtype=np.int64)
    for scene_id in np.unique(scene_ids):
        sel = np.flatnonzero(scene_ids == scene_id)
        level_ids[sel] = rng.integers(len(scenes[scene_id]), size=sel.size)
        first = scenes[scene_id][0]
        height, width = first.stacks.shape
        if first.centres is not None:         # a partial GT: labelled centres only
            ys[sel], xs[sel] = np.divmod(first.centres[rng.integers(first.centres.size,
                                                                    size=sel.size)], width)
            continue
        margin = first.stacks.margin
        low, high = first.centre_rows or (margin, height - margin)
        ys[sel] = rng.integers(low, high, size=sel.size)
        xs[sel] = rng.integers(margin, width - margin, size=sel.size)
    return scene_ids, level_ids, ys, xs


def sample_batch(scenes: list, rng: np.random.Generator, batch_size: int):
    """One training batch (:func:`draw_indices`).

    Returns:
        (input_x, input_y, labels): float32 (B, n_views, width, C) twice, in
        [0, 1], and float32 (B, 1, 1, 1) disparities.
    """
    scene_ids, level_ids, ys, xs = draw_indices(scenes, rng, batch_size)
    first = scenes[0][0].stacks
    shape = (batch_size, first.n_views, 2 * first.margin + 1, first.rows.shape[-1])
    px, py = np.empty(shape, np.float32), np.empty(shape, np.float32)
    labels = np.empty(batch_size, np.float32)
    for scene_id, level_id in set(zip(scene_ids.tolist(), level_ids.tolist())):
        idx = np.flatnonzero((scene_ids == scene_id) & (level_ids == level_id))
        source = scenes[scene_id][level_id]
        px[idx], py[idx] = epi.cut_patch_pairs(source.stacks, ys[idx], xs[idx])
        labels[idx] = source.label[ys[idx], xs[idx]]
    return px, py, labels.reshape(-1, 1, 1, 1)


def batch_generator(stream: int, seed: int, step: int) -> np.random.Generator:
    """The generator of batch ``step`` of ``stream`` under ``seed``."""
    return np.random.default_rng([stream, seed, step])


class PatchDataset(keras.utils.PyDataset):
    """``steps`` training batches starting at global step ``first_step``.

    Item ``i`` is batch ``first_step + i`` of the stream: a pure function of
    (stream, seed, step), whatever was drawn before.

    Args:
        scenes: ``cache.load_cache(...).train``.
        batch_size: B (the paper's 128).
        steps: number of batches (``len(self)``).
        seed: the run's seed.
        first_step: global step of item 0 (a resumed run's step).
        stream: :data:`TRAIN_STREAM` or :data:`BN_STREAM`.
        transform: ``transform(px, py, rng) -> (px, py)``, applied to each
            batch with the batch's own generator (after the draw, so the
            draw is the same with or without it), or None (the paper's).
        **kwargs: ``keras.utils.PyDataset`` options (workers, ...).

    Items: ``({"input_x": (B, 9, 29, 3), "input_y": (B, 9, 29, 3)}, labels (B, 1, 1, 1))``;
    a label is NaN only for a sample of a scene without GT (kind "none").
    """

    def __init__(self, scenes: list, batch_size: int, steps: int, seed: int = 0,
                 first_step: int = 0, stream: int = TRAIN_STREAM, transform=None, **kwargs):
        super().__init__(**kwargs)
        if not scenes:
            raise ValueError("PatchDataset needs at least one training scene")
        if batch_size < 1 or steps < 0 or first_step < 0:
            raise ValueError(f"PatchDataset: batch_size must be >= 1 and steps, first_step >= 0, "
                             f"got {batch_size}, {steps}, {first_step}")
        self.scenes = scenes
        self.batch_size = batch_size
        self.steps = steps
        self.seed = seed
        self.first_step = first_step
        self.stream = stream
        self.transform = transform

    def __len__(self) -> int:
        return self.steps

    def batch_at(self, step: int):
        """(input_x, input_y, labels) of global step ``step`` (see :func:`sample_batch`)."""
        rng = batch_generator(self.stream, self.seed, step)
        px, py, labels = sample_batch(self.scenes, rng, self.batch_size)
        if self.transform is not None:
            px, py = self.transform(px, py, rng)
        return px, py, labels

    def __getitem__(self, index: int):
        if not 0 <= index < self.steps:
            raise IndexError(f"PatchDataset index {index} outside [0, {self.steps})")
        px, py, labels = self.batch_at(self.first_step + index)
        return {"input_x": px, "input_y": py}, labels
