"""Disparity-preserving augmentations of light fields and of EPI patch pairs.

Geometric ones change the light field in a way that keeps every centre-view
disparity (with the benchmark's convention
``view[r, c](y - d (r - c0), x - d (c - c0)) == centre(y, x)``):

* :func:`mirror`: left-right flip of every view with the view columns
  reversed, ``L'[r, c](y, x) = L[r, G-1-c](y, W-1-x)``;
* :func:`flip`: the same upside down, ``L'[r, c](y, x) = L[G-1-r, c](H-1-y, x)``;
* :func:`transpose`: ``L'[r, c](y, x) = L[c, r](x, y)``.

On patch pairs (``input_x`` left view first, ``input_y`` top view first) each
is a re-indexing, so training applies them to sampled patches
(:func:`mirror_patches` ...) at no cost: the patch pair of the transformed
light field at the transformed pixel equals the transformed patch pair.
Their products are the 8 symmetries of :data:`SYMMETRIES`
(:func:`apply_symmetry`), over which inference can take the median
(``evaluate.py --tta``).
Photometric ones (gamma, per-channel gain, Gaussian noise) act on intensities
only. :func:`augment_batch` applies them at random to a training batch.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .config import AUGMENTATIONS
from .lightfield import LightField


def _remap(lf: LightField, key_of, image_of, map_of) -> LightField:
    views = {key: np.ascontiguousarray(image_of(lf.views[key_of(key)])) for key in lf.views}
    gt = None if lf.gt_disp is None else np.ascontiguousarray(map_of(lf.gt_disp))
    masks = {name: np.ascontiguousarray(map_of(mask)) for name, mask in lf.masks.items()}
    return dataclasses.replace(lf, views=views, gt_disp=gt, masks=masks, path=None)


def mirror(lf: LightField) -> LightField:
    """Left-right mirrored light field (module docstring); same disparities, mirrored."""
    last = lf.grid - 1
    return _remap(lf, lambda k: (k[0], last - k[1]), lambda v: v[:, ::-1], lambda m: m[:, ::-1])


def flip(lf: LightField) -> LightField:
    """Upside-down light field (module docstring); same disparities, flipped."""
    last = lf.grid - 1
    return _remap(lf, lambda k: (last - k[0], k[1]), lambda v: v[::-1], lambda m: m[::-1])


def transpose(lf: LightField) -> LightField:
    """Transposed light field (module docstring): rows become columns, in views and pixels."""
    return _remap(lf, lambda k: (k[1], k[0]), lambda v: v.transpose(1, 0, 2), lambda m: m.T)


def mirror_patches(px, py):
    """Patches of :func:`mirror` at (y, W-1-x) from those at (y, x): (B, V, W, C) each."""
    return px[:, ::-1, ::-1], py


def flip_patches(px, py):
    """Patches of :func:`flip` at (H-1-y, x) from those at (y, x)."""
    return px, py[:, ::-1, ::-1]


def transpose_patches(px, py):
    """Patches of :func:`transpose` at (x, y) from those at (y, x): the branches swap."""
    return py, px


SYMMETRIES = tuple((m, f, t) for t in (False, True) for f in (False, True) for m in (False, True))
"""The 8 disparity-preserving symmetries of a light field: (mirror, flip,
transpose) flags, applied in that order; together the dihedral group of the
square (identity first)."""


def symmetry_name(symmetry) -> str:
    """``"identity"``, ``"mirror"``, ``"mirror+flip+transpose"``, ..."""
    names = [name for name, on in zip(("mirror", "flip", "transpose"), symmetry) if on]
    return "+".join(names) or "identity"


def apply_symmetry(px, py, symmetry):
    """The patch pair of a symmetric copy of the light field at the image of
    the pixel (:func:`mirror_patches`, :func:`flip_patches`,
    :func:`transpose_patches`): it has the same disparity as (px, py).

    Args:
        px, py: (B, V, W, C) patches, ``input_y`` top view first.
        symmetry: (mirror, flip, transpose) flags, one of :data:`SYMMETRIES`.

    Returns:
        (px, py) of the transformed light field, views of the inputs.
    """
    do_mirror, do_flip, do_transpose = symmetry
    if do_mirror:
        px, py = mirror_patches(px, py)
    if do_flip:
        px, py = flip_patches(px, py)
    if do_transpose:
        px, py = transpose_patches(px, py)
    return px, py


@dataclasses.dataclass(frozen=True)
class AugmentSettings:
    """Probabilities and ranges of :func:`augment_batch`.

    Attributes:
        mirror, flip, transpose: probability of each geometric augmentation per sample.
        gamma: (low, high) of a log-uniform gamma, ``p ** gamma``, per sample.
        gain: (low, high) of a uniform per-channel gain, per sample.
        noise: standard deviation of additive Gaussian noise (intensities in [0, 1]).
    """

    mirror: float = 0.5
    flip: float = 0.5
    transpose: float = 0.5
    gamma: tuple = (0.8, 1.25)
    gain: tuple = (0.9, 1.1)
    noise: float = 0.01


def settings_for(name: str) -> AugmentSettings | None:
    """The :class:`AugmentSettings` of a ``--augment`` choice
    (:data:`epi_orm_keras.config.AUGMENTATIONS`).

    Args:
        name: "none" (None: no augmentation, the original), "symmetries" (the
            three geometric ones, each with probability 1/2, so every batch
            sample is one of the 8 symmetries with equal chance; intensities
            unchanged) or "all" (these and the photometric ones).

    Raises:
        ValueError: an unknown name.
    """
    if name == "none":
        return None
    if name == "symmetries":
        return AugmentSettings(gamma=(1.0, 1.0), gain=(1.0, 1.0), noise=0.0)
    if name == "all":
        return AugmentSettings()
    raise ValueError(f"augment must be one of {', '.join(AUGMENTATIONS)}, got {name!r}")


def augment_batch(px, py, rng: np.random.Generator, settings: AugmentSettings = AugmentSettings()):
    """Random disparity-preserving augmentations of a batch of patch pairs.

    Args:
        px, py: float32 (B, V, W, C) in [0, 1] (square patches are not needed:
            the transpose swaps the two branches, which share one shape).
        rng: the batch's generator (draws a fixed number of values per batch,
            so the batch stays a pure function of its generator's seed).
        settings: :class:`AugmentSettings`.

    Returns:
        (px, py) augmented, float32 in [0, 1]; labels are unchanged.
    """
    px, py = np.array(px, np.float32), np.array(py, np.float32)
    batch, channels = len(px), px.shape[-1]
    draws = rng.random((3, batch))
    chosen = draws < np.array([[settings.mirror], [settings.flip], [settings.transpose]])
    for i in range(batch):
        a, b = apply_symmetry(px[i:i + 1], py[i:i + 1], tuple(chosen[:, i]))
        px[i], py[i] = a[0].copy(), b[0].copy()     # a, b may view each other's rows
    if settings.gamma == (1, 1) and settings.gain == (1, 1) and settings.noise == 0:
        return px, py                               # no photometric change ("symmetries")
    gamma = np.exp(rng.uniform(np.log(settings.gamma[0]), np.log(settings.gamma[1]), batch))
    gain = rng.uniform(settings.gain[0], settings.gain[1], (batch, channels))
    shape = (batch, 1, 1, channels)
    out = []
    for patch in (px, py):
        patch = np.power(patch, gamma.reshape(-1, 1, 1, 1)) * gain.reshape(shape)
        patch = patch + rng.normal(0.0, settings.noise, patch.shape)
        out.append(np.clip(patch, 0.0, 1.0).astype(np.float32))
    return out[0], out[1]
