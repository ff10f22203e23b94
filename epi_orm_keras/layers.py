"""The Oriented Relation Module's relation layer (paper Sec. 3.3, Fig. 3); its
two 1x1 projections are plain ``Conv2D`` layers with the original names.
"""

from __future__ import annotations

import keras
from keras import ops


@keras.saving.register_keras_serializable(package="epi_orm")
class OrientedRelation(keras.layers.Layer):
    """Relation features between EPI positions, ReLU, concatenated to the input.

    With u, v the projections flattened to (h w, f), R = u v^T (the paper's
    F3). ``crop_centre_row`` (the first ORM) keeps the centre row's relations,
    F4[hh, ww, i] = <u[h//2, i], v[hh, ww]>, computed from that row alone;
    else F4[hh, ww, q] = R[hh w + ww, q]. Output F5 = concat(x, ReLU(F4)).

    Call args:
        inputs: [x (B, h, w, C), u (B, h, w, f), v (B, h, w, f)].

    Returns:
        (B, h, w, C + w) when cropping, else (B, h, w, C + h w).
    """

    def __init__(self, crop_centre_row: bool = True, **kwargs):
        super().__init__(**kwargs)
        self.crop_centre_row = bool(crop_centre_row)

    def call(self, inputs):
        x, u, v = inputs
        if self.crop_centre_row:
            centre = ops.shape(u)[1] // 2
            u_centre = u[:, centre]                                     # (B, w, f)
            relation = ops.einsum("bhwf,bif->bhwi", v, u_centre)        # (B, h, w, w)
        else:
            batch, height, width, filters = ops.shape(u)
            u_flat = ops.reshape(u, (-1, height * width, filters))
            v_flat = ops.reshape(v, (-1, height * width, filters))
            relation = ops.einsum("bpf,bqf->bpq", u_flat, v_flat)        # (B, hw, hw)
            relation = ops.reshape(relation, (-1, height, width, height * width))
        relation = ops.cast(ops.relu(relation), x.dtype)
        return ops.concatenate([x, relation], axis=-1)

    def compute_output_shape(self, input_shape):
        x_shape = input_shape[0]
        height, width, channels = x_shape[1], x_shape[2], x_shape[3]
        if self.crop_centre_row:
            extra = width
        else:
            extra = None if height is None or width is None else height * width
        total = None if channels is None or extra is None else channels + extra
        return (x_shape[0], height, width, total)

    def get_config(self):
        config = super().get_config()
        config["crop_centre_row"] = self.crop_centre_row
        return config
