"""Symmetric augmentation: each training sample replaced by one of the 8
disparity-preserving symmetric copies of its light field (mirror, flip,
transpose and their products, :data:`epi_orm_keras.symmetry.SYMMETRIES`),
each with probability 1/8; intensities and labels unchanged.

Not the paper's recipe (which trains on the patches as cut). It plugs into
the core's training as a batch transform (``training.TrainingHooks.transform``),
drawn from the batch's own generator, so the batch stays a pure function of
(seed, step) and a resumed run continues exactly. NOTES.md has the rule, the
runs and the verdict (no gain at this budget).
"""

from __future__ import annotations

import numpy as np

from epi_orm_keras.symmetry import apply_symmetry


def symmetric_copies(px, py, rng: np.random.Generator):
    """Each sample of a batch as one of its 8 symmetric copies, at random.

    Args:
        px, py: float32 (B, V, W, C) patch pairs (``input_y`` top view first).
        rng: the batch's generator; draws 3 x B uniforms.

    Returns:
        (px, py) float32 (B, V, W, C): sample i is
        ``apply_symmetry(px[i], py[i], (mirror_i, flip_i, transpose_i))`` with
        each flag on with probability 1/2.
    """
    px, py = np.array(px, np.float32), np.array(py, np.float32)
    chosen = rng.random((3, len(px))) < 0.5
    for i in range(len(px)):
        a, b = apply_symmetry(px[i:i + 1], py[i:i + 1], tuple(chosen[:, i]))
        px[i], py[i] = a[0].copy(), b[0].copy()     # a, b may view each other's rows
    return px, py
