"""The Oriented Relation Module's relation layer (paper Sec. 3.3, Fig. 3).

The ORM's two 1x1 projections are ordinary ``Conv2D`` layers (so they keep the
original names ``ORM_1x1_1_<name>`` / ``ORM_1x1_2_<name>`` and their weights);
:class:`OrientedRelation` takes the patch and both projections and produces
F5 = concat(x, ReLU(F4)).
"""

from __future__ import annotations

import keras
from keras import ops


@keras.saving.register_keras_serializable(package="epi_orm")
class OrientedRelation(keras.layers.Layer):
    """Relation features between EPI positions, ReLU, concatenated to the input.

    With u, v the two 1x1 projections of x, flattened to (h*w, f):
    R = u v^T, R[p, q] = <u[p], v[q]> (the paper's F3).

    * ``crop_centre_row=True`` (first ORM, on the 9x29 patch): only the centre
      EPI row's relations, F4[hh, ww, i] = <u[h//2, i], v[hh, ww]>: shape
      (h, w, w). Computed directly from the centre row of u, so the (h*w)^2
      product is never formed (same numbers, fewer FLOPs).
    * ``crop_centre_row=False`` (second ORM, on 1x15 features): all relations
      reshaped, F4[hh, ww, q] = R[hh*w + ww, q]: shape (h, w, h*w).

    Call args:
        inputs: list [x (B, h, w, C), u (B, h, w, f), v (B, h, w, f)].

    Returns:
        (B, h, w, C + w) when cropping, else (B, h, w, C + h*w).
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


@keras.saving.register_keras_serializable(package="epi_orm")
class BatchNormalization(keras.layers.BatchNormalization):
    """``keras.layers.BatchNormalization`` with TensorFlow's fused kernel.

    Named like Keras' class on purpose: a ``.weights.h5`` file keys each
    layer's variables by its class name, so the same name keeps the files of
    the two layers interchangeable (the bundled weights were saved with Keras'
    layer). It is registered as ``epi_orm>BatchNormalization`` for ``.keras``
    files.

    The same layer as Keras' (same variables ``gamma``, ``beta``,
    ``moving_mean``, ``moving_variance``, same config and saved weights, so
    files move between the two both ways); only the computation differs. Under
    the TensorFlow backend, for 4-D channels-last inputs without a mask or
    renormalisation, it calls ``FusedBatchNormV3``: one pass for the batch
    statistics and the normalisation, one for the gradient, where Keras' op
    graph runs several elementwise and reduction passes (benchmarks/RESULTS.md).
    Inputs stay in the compute dtype (bf16 under ``mixed_bfloat16``), the
    statistics, ``gamma`` and ``beta`` in float32, as Keras computes them.
    Training mode updates the moving statistics exactly as Keras does
    (``moving = moving * momentum + batch * (1 - momentum)``, batch variance
    biased). Every other case, and the JAX and PyTorch backends, run the
    parent's keras.ops code. Opt-in (``build_model(..., batch_norm="fused")``,
    ``train.py --fused-bn``); README "deviations" says why it is not the default.
    """

    def _fused(self, inputs, mask) -> bool:
        return (keras.backend.backend() == "tensorflow" and mask is None and not self.renorm
                and self.center and self.scale and len(inputs.shape) == 4
                and self.axis in (-1, 3) and not self.synchronized)

    def call(self, inputs, training=None, mask=None):
        if not self._fused(inputs, mask):
            return super().call(inputs, training=training, mask=mask)
        import tensorflow as tf

        x = inputs if inputs.dtype in (tf.float32, tf.bfloat16, tf.float16) else tf.cast(
            inputs, tf.float32)
        gamma = tf.cast(self.gamma, tf.float32)
        beta = tf.cast(self.beta, tf.float32)
        if training and self.trainable:
            y, mean, variance, _, _, _ = tf.raw_ops.FusedBatchNormV3(
                x=x, scale=gamma, offset=beta, mean=tf.constant([], tf.float32),
                variance=tf.constant([], tf.float32), epsilon=self.epsilon,
                exponential_avg_factor=1.0, data_format="NHWC", is_training=True)
            # The kernel returns the unbiased (n - 1) batch variance; Keras keeps the biased one.
            count = tf.cast(tf.size(x) // tf.shape(x)[-1], tf.float32)
            variance = variance * (count - 1.0) / count
            mean, variance = tf.stop_gradient(mean), tf.stop_gradient(variance)
            self.moving_mean.assign(self.moving_mean * self.momentum
                                    + mean * (1.0 - self.momentum))
            self.moving_variance.assign(self.moving_variance * self.momentum
                                        + variance * (1.0 - self.momentum))
        else:
            y, _, _, _, _, _ = tf.raw_ops.FusedBatchNormV3(
                x=x, scale=gamma, offset=beta, mean=tf.cast(self.moving_mean, tf.float32),
                variance=tf.cast(self.moving_variance, tf.float32), epsilon=self.epsilon,
                exponential_avg_factor=1.0, data_format="NHWC", is_training=False)
        return tf.cast(y, self.compute_dtype)
