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
:class:`SupervisedAndPhotometric` is the training loss that adds it, weighted,
to the paper's MAE for samples without a label.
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


def pack_targets(labels, has_label, input_x, input_y):
    """The targets :class:`SupervisedAndPhotometric` reads, as one array per sample.

    Keras hands a loss only (y_true, y_pred), so the patches travel in y_true.

    Args:
        labels: (B, 1, 1, 1) disparities (any value where there is no label).
        has_label: (B,) 1 where the label is GT, 0 where the loss must be photometric.
        input_x, input_y: (B, V, W, C) patches.

    Returns:
        numpy float32 (B, 1, 1, 2 + 2 V W C): [label, has_label, input_x, input_y].
    """
    import numpy as np

    batch = len(labels)
    return np.concatenate([np.nan_to_num(np.asarray(labels, np.float32)).reshape(batch, 1),
                           np.asarray(has_label, np.float32).reshape(batch, 1),
                           np.asarray(input_x, np.float32).reshape(batch, -1),
                           np.asarray(input_y, np.float32).reshape(batch, -1)],
                          axis=1).reshape(batch, 1, 1, -1)


@keras.saving.register_keras_serializable(package="epi_orm")
class SupervisedAndPhotometric(keras.losses.Loss):
    """The paper's MAE where a sample has GT, ``weight`` x :func:`photometric_error`
    where it has none, averaged over the batch.

    Args:
        patch_shape: (V, W, C) of the patches packed in y_true (:func:`pack_targets`).
        weight: weight of the photometric term.
        texture_threshold: see the module docstring.
    """

    def __init__(self, patch_shape=(9, 29, 3), weight: float = 1.0,
                 texture_threshold: float = DEFAULT_TEXTURE_THRESHOLD, name="mae_photometric",
                 **kwargs):
        super().__init__(name=name, **kwargs)
        self.patch_shape = tuple(int(v) for v in patch_shape)
        self.weight = float(weight)
        self.texture_threshold = float(texture_threshold)

    def call(self, y_true, y_pred):
        size = self.patch_shape[0] * self.patch_shape[1] * self.patch_shape[2]
        packed = ops.reshape(y_true, (-1, 2 + 2 * size))
        label, has_label = packed[:, 0], packed[:, 1]
        input_x = ops.reshape(packed[:, 2:2 + size], (-1, *self.patch_shape))
        input_y = ops.reshape(packed[:, 2 + size:], (-1, *self.patch_shape))
        disparity = ops.reshape(ops.cast(y_pred, packed.dtype), (-1,))
        supervised = ops.abs(disparity - ops.where(has_label > 0, label, disparity))
        photometric = photometric_error(input_x, input_y, disparity, self.texture_threshold)
        return has_label * supervised + (1.0 - has_label) * self.weight * photometric

    def get_config(self):
        return {**super().get_config(), "patch_shape": self.patch_shape, "weight": self.weight,
                "texture_threshold": self.texture_threshold}
