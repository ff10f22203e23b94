"""Training batches drawn as the original's generator draws them (paper
Sec. 4.1), and the seeded ``keras.utils.PyDataset`` that feeds ``model.fit``.

Per sample: a scene and a refocus level uniformly, a centre uniform in
[m, H - m) x [m, W - m) (within ``centre_rows`` for a scene with a held-out
part, over the labelled pixels of a partial GT), labelled ``gt - alpha``.
Batch ``k`` is a pure function of ``(stream, seed, k)``, so a resumed run
continues the same stream without saved generator state.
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
    """(scene_ids, level_ids, ys, xs), each int64 (B,), of one batch drawn
    from ``scenes`` (:attr:`cache.Cache.train`) with ``rng``."""
    scene_ids = rng.integers(len(scenes), size=batch_size)
    level_ids = np.empty(batch_size, dtype=np.int64)
    ys = np.empty(batch_size, dtype=np.int64)
    xs = np.empty(batch_size, dtype=np.int64)
    for scene_id in np.unique(scene_ids):
        sel = np.flatnonzero(scene_ids == scene_id)
        scene = scenes[scene_id]
        level_ids[sel] = rng.integers(len(scene.levels), size=sel.size)
        height, width = scene.shape
        if scene.centres is not None:         # a partial GT: labelled centres only
            ys[sel], xs[sel] = np.divmod(scene.centres[rng.integers(scene.centres.size,
                                                                    size=sel.size)], width)
            continue
        low, high = scene.centre_rows or (scene.margin, height - scene.margin)
        ys[sel] = rng.integers(low, high, size=sel.size)
        xs[sel] = rng.integers(scene.margin, width - scene.margin, size=sel.size)
    return scene_ids, level_ids, ys, xs


def sample_batch(scenes: list, rng: np.random.Generator, batch_size: int):
    """One training batch (:func:`draw_indices`).

    Returns:
        (input_x, input_y, labels): float32 (B, V, 2m + 1, C) twice, in
        [0, 1], and float32 (B, 1, 1, 1) disparities.
    """
    scene_ids, level_ids, ys, xs = draw_indices(scenes, rng, batch_size)
    px = py = None
    labels = np.empty(batch_size, np.float32)
    for scene_id, level_id in set(zip(scene_ids.tolist(), level_ids.tolist())):
        idx = np.flatnonzero((scene_ids == scene_id) & (level_ids == level_id))
        level = scenes[scene_id].levels[level_id]
        cut_x, cut_y = epi.cut_patch_pairs(level.stacks, ys[idx], xs[idx])
        if px is None:
            px = np.empty((batch_size,) + cut_x.shape[1:], np.float32)
            py = np.empty_like(px)
        px[idx], py[idx] = cut_x, cut_y
        labels[idx] = level.label[ys[idx], xs[idx]]
    return px, py, labels.reshape(-1, 1, 1, 1)


def batch_generator(stream: int, seed: int, step: int) -> np.random.Generator:
    """The generator of batch ``step`` of ``stream`` under ``seed``."""
    return np.random.default_rng([stream, seed, step])


class PatchDataset(keras.utils.PyDataset):
    """``steps`` batches; item ``i`` is batch ``first_step + i`` of the stream.

    Args:
        scenes: :attr:`cache.Cache.train`.
        batch_size: B (the paper's 128).
        steps: ``len(self)``.
        seed: the run's seed.
        first_step: global step of item 0 (a resumed run's step).
        stream: :data:`TRAIN_STREAM` or :data:`BN_STREAM`.
        transform: None (the paper's), or ``transform(px, py, rng) -> (px, py)``
            applied after the draw with the batch's generator: the seam
            through which a study changes the batches.
        **kwargs: ``keras.utils.PyDataset`` options.

    Items: ``({"input_x": (B, 9, 29, 3), "input_y": (B, 9, 29, 3)}, labels (B, 1, 1, 1))``;
    NaN labels only for scenes of kind ``none``.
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

    @property
    def num_batches(self):
        """None: Keras streams the batches (``itertools.count``) instead of
        listing every index of a run of up to ``MAX_STEPS`` batches; ``fit``'s
        ``steps_per_epoch`` ends each epoch."""
        return None

    def batch_at(self, step: int):
        """:func:`sample_batch` of global step ``step``, transformed."""
        rng = batch_generator(self.stream, self.seed, step)
        px, py, labels = sample_batch(self.scenes, rng, self.batch_size)
        if self.transform is not None:
            px, py = self.transform(px, py, rng)
        return px, py, labels

    def __getitem__(self, index: int):
        if index < 0:                # past ``steps`` the stream goes on: Keras reads one ahead
            raise IndexError(f"PatchDataset index {index} is negative")
        px, py, labels = self.batch_at(self.first_step + index)
        return {"input_x": px, "input_y": py}, labels
