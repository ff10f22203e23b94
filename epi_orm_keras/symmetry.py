"""The 8 disparity-preserving symmetries of a light field and of its patch
pairs (``--tta``, a deviation: the paper predicts once): products of
:func:`mirror` ``L[r, G-1-c](y, W-1-x)``, :func:`flip` ``L[G-1-r, c](H-1-y, x)``
and :func:`transpose` ``L[c, r](x, y)``. On patch pairs (training order) each
is a re-indexing equal to the pair of the transformed light field.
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
    """(px, py) of the symmetric copy ``symmetry`` (mirror, flip, transpose
    flags) at the pixel's image: the same disparity; views of the (B, V, W, C)
    inputs, ``py`` top view first."""
    do_mirror, do_flip, do_transpose = symmetry
    if do_mirror:
        px, py = mirror_patches(px, py)
    if do_flip:
        px, py = flip_patches(px, py)
    if do_transpose:
        px, py = transpose_patches(px, py)
    return px, py
