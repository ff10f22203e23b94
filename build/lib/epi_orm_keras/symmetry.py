"""The 8 disparity-preserving symmetries of a light field and of EPI patch
pairs (test-time symmetries, ``evaluate.py --tta``; a deviation from the
paper, which predicts once).

Geometric ones change the light field in a way that keeps every centre-view
disparity (with the benchmark's convention
``view[r, c](y - d (r - c0), x - d (c - c0)) == centre(y, x)``):

* :func:`mirror`: left-right flip of every view with the view columns
  reversed, ``L'[r, c](y, x) = L[r, G-1-c](y, W-1-x)``;
* :func:`flip`: the same upside down, ``L'[r, c](y, x) = L[G-1-r, c](H-1-y, x)``;
* :func:`transpose`: ``L'[r, c](y, x) = L[c, r](x, y)``.

On patch pairs (``input_x`` left view first, ``input_y`` top view first) each
is a re-indexing (:func:`mirror_patches` ...): the patch pair of the
transformed light field at the transformed pixel equals the transformed patch
pair. Their products are the 8 symmetries of :data:`SYMMETRIES`
(:func:`apply_symmetry`), over which inference takes the median.
"""

from __future__ import annotations

import dataclasses

import numpy as np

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
