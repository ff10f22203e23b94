"""A self-supervised photometric loss on EPI patches, for light fields without GT.

In an EPI, a scene point at disparity d traces a line: with the disparity
convention of the benchmark, view ``v`` shows the centre pixel at
``m - d * (v - c)`` along the patch width (c the centre view, m the centre
column, 4 and 14 for 9x29 patches; top view first for ``input_y``, left view
first for ``input_x``). So at the right disparity, every view sampled along that
line matches the centre view: the photometric error

    E(d) = mean over views v, colour channels of |P[v, m - d (v - c)] - P[c, m]|

is smallest at the true d, and with linear interpolation between columns it is
differentiable in d. Two refinements make it usable as a training signal:

* Occlusion: a point hidden in some views is hidden on one side of the centre
  view only (for the usual single occluder), so each EPI uses the better of its
  two half-EPIs (views left of / right of the centre).
* Texture: where the centre row is flat along the EPI, E does not constrain d.
  Each EPI's error is weighted by ``min(1, g / texture_threshold)``, with g the
  centre view's mean absolute central difference along the EPI at the pixel.

:func:`photometric_error` is written with ``keras.ops`` (any backend);
:class:`PhotometricWhereUnlabelled` is the training loss that uses it, weighted,
in place of the paper's MAE for samples without a label (a loss of the inputs,
through ``Model.compute_loss``). It plugs into the core's training as its
input loss (``training.TrainingHooks.input_loss``); the scenes without GT come
in as ``--extra-scenes`` folders without a GT file (kind "none"). NOTES.md has
the rule, the runs and the verdict.
"""

from __future__ import annotations

import keras
from keras import ops

DEFAULT_TEXTURE_THRESHOLD = 0.02
"""Central difference (in [0, 1] intensity units) at which an EPI gets full weight."""


def sample_along_epi(patch, disparity):
    """Each view of an EPI patch sampled on the line of ``disparity`` through its centre pixel.

    Args:
        patch: (B, V, W, C) EPI patches (views along axis 1, centre view V // 2,
            centre column W // 2).
        disparity: (B,) disparities.

    Returns:
        (B, V, C): view v at column ``W // 2 - d * (v - V // 2)``, linearly
        interpolated, clamped to the patch.
    """
    views, width, channels = patch.shape[1], patch.shape[2], patch.shape[3]
    offsets = ops.cast(ops.arange(views), patch.dtype) - views // 2
    position = width // 2 - ops.cast(disparity, patch.dtype)[:, None] * offsets[None, :]
    position = ops.clip(position, 0.0, width - 1.0)
    lower = ops.floor(position)
    fraction = (position - lower)[..., None]                                    # (B, V, 1)
    lower = ops.cast(lower, "int32")
    upper = ops.minimum(lower + 1, width - 1)

    def gather(index):
        index = ops.broadcast_to(index[:, :, None, None], (ops.shape(patch)[0], views, 1,
                                                            channels))
        return ops.take_along_axis(patch, index, axis=2)[:, :, 0, :]            # (B, V, C)

    return (1.0 - fraction) * gather(lower) + fraction * gather(upper)


def epi_error(patch, disparity, texture_threshold: float = DEFAULT_TEXTURE_THRESHOLD):
    """Occlusion-aware, texture-weighted photometric error of one EPI.

    Args:
        patch: (B, V, W, C).
        disparity: (B,).
        texture_threshold: see the module docstring.

    Returns:
        (error, weight), both (B,): the better half-EPI's mean absolute
        difference to the centre pixel, and the texture weight in [0, 1].
    """
    views, width = patch.shape[1], patch.shape[2]
    centre_view, centre = views // 2, width // 2
    samples = sample_along_epi(patch, disparity)                                 # (B, V, C)
    reference = patch[:, centre_view, centre, :]                                 # (B, C)
    difference = ops.mean(ops.abs(samples - reference[:, None, :]), axis=-1)     # (B, V)
    before = ops.mean(difference[:, :centre_view], axis=1)
    after = ops.mean(difference[:, centre_view + 1:], axis=1)
    gradient = ops.mean(ops.abs(patch[:, centre_view, centre + 1, :]
                                - patch[:, centre_view, centre - 1, :]), axis=-1) / 2.0
    weight = ops.minimum(1.0, gradient / texture_threshold)
    return ops.minimum(before, after), ops.stop_gradient(weight)


def photometric_error(input_x, input_y, disparity,
                      texture_threshold: float = DEFAULT_TEXTURE_THRESHOLD):
    """The self-supervised loss of patch pairs at a predicted disparity (module docstring).

    Args:
        input_x, input_y: (B, V, W, C) horizontal and vertical EPI patches, in
            the training layout ("top-first" ``input_y``).
        disparity: (B,) or (B, 1, 1, 1) predicted disparities.
        texture_threshold: see the module docstring.

    Returns:
        (B,): the mean over the two EPIs of texture weight x error.
    """
    disparity = ops.reshape(disparity, (-1,))
    error_x, weight_x = epi_error(input_x, disparity, texture_threshold)
    error_y, weight_y = epi_error(input_y, disparity, texture_threshold)
    return (weight_x * error_x + weight_y * error_y) / 2.0


@keras.saving.register_keras_serializable(package="epi_orm_photometric")
class PhotometricWhereUnlabelled:
    """The paper's MAE where a sample has a label, ``weight`` x
    :func:`photometric_error` where it has none (a NaN label).

    It needs the patches as well as the labels, so it is a loss of the model's
    inputs: :class:`~epi_orm_keras.model.EPIORM` calls it from
    ``compute_loss`` when it is the model's :attr:`~epi_orm_keras.model.EPIORM.input_loss`.

    Args:
        weight: weight of the photometric term.
        texture_threshold: see the module docstring.
    """

    def __init__(self, weight: float = 1.0, texture_threshold: float = DEFAULT_TEXTURE_THRESHOLD):
        self.weight = float(weight)
        self.texture_threshold = float(texture_threshold)

    def __call__(self, x, y, y_pred):
        """Per-sample losses.

        Args:
            x: the model inputs, ``{"input_x", "input_y"}`` or ``[input_x, input_y]``,
                (B, V, W, C) each, top-first ``input_y``.
            y: (B, 1, 1, 1) labels, NaN where a sample has none.
            y_pred: (B, 1, 1, 1) predicted disparities.

        Returns:
            (B,) losses.
        """
        input_x, input_y = (x["input_x"], x["input_y"]) if isinstance(x, dict) else x
        disparity = ops.reshape(ops.cast(y_pred, "float32"), (-1,))
        label = ops.reshape(ops.cast(y, "float32"), (-1,))
        has_label = ops.isfinite(label)
        supervised = ops.abs(disparity - ops.where(has_label, label, 0.0))
        photometric = photometric_error(ops.cast(input_x, "float32"), ops.cast(input_y, "float32"),
                                        disparity, self.texture_threshold)
        return ops.where(has_label, supervised, self.weight * photometric)

    def get_config(self) -> dict:
        return {"weight": self.weight, "texture_threshold": self.texture_threshold}

    @classmethod
    def from_config(cls, config):
        return cls(**config)
