"""Inputs and BN statistics for the model tests (test_model, test_inference)."""

import keras
import numpy as np


def random_inputs(n=6, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.random((n, 9, 29, 3), dtype=np.float32), rng.random((n, 9, 29, 3), dtype=np.float32))


def randomise_bn(model, seed=0):
    """Non-trivial BN statistics so that a mis-mapped BN changes predictions."""
    rng = np.random.default_rng(seed)
    for layer in model.layers:
        if isinstance(layer, keras.layers.BatchNormalization):
            gamma, beta, mean, var = layer.get_weights()
            layer.set_weights([1 + 0.1 * rng.standard_normal(gamma.shape).astype("float32"),
                               0.1 * rng.standard_normal(beta.shape).astype("float32"),
                               0.1 * rng.standard_normal(mean.shape).astype("float32"),
                               rng.uniform(0.5, 1.5, var.shape).astype("float32")])
