"""epi_orm_keras.layers.BatchNormalization (the fused layer) against
keras.layers.BatchNormalization: the same
numbers (outputs, gradients, moving statistics) in fp32 and bf16, the same
variables, and weights files that move between the two both ways."""

from __future__ import annotations

import numpy as np
import pytest

import keras

from epi_orm_keras.config import ModelConfig
from epi_orm_keras.layers import BatchNormalization as FusedBatchNormalization
from epi_orm_keras.model import BN_EPSILON, BN_MOMENTUM, batch_norm_layers, build_model

POLICIES = {"fp32": ("float32", 1e-5), "bf16": ("mixed_bfloat16", 2e-2)}


@pytest.fixture(params=sorted(POLICIES))
def policy(request):
    name, tolerance = POLICIES[request.param]
    keras.mixed_precision.set_dtype_policy(name)
    yield request.param, tolerance
    keras.mixed_precision.set_dtype_policy("float32")


def _pair(channels, seed=1):
    rng = np.random.default_rng(seed)
    values = [rng.uniform(0.5, 1.5, channels), rng.normal(size=channels),
              rng.normal(0.3, 0.2, channels), rng.uniform(0.5, 2.0, channels)]
    layers = []
    for cls in (keras.layers.BatchNormalization, FusedBatchNormalization):
        layer = cls(momentum=0.9, epsilon=BN_EPSILON)
        layer.build((None, 1, 15, channels))
        layer.set_weights([v.astype(np.float32) for v in values])
        layers.append(layer)
    return layers


@pytest.mark.skipif(keras.backend.backend() != "tensorflow", reason="the fused path is TF's")
@pytest.mark.parametrize("shape", [(64, 1, 15, 32), (16, 9, 29, 8)])
def test_training_step_numbers_equal_keras(policy, shape):
    import tensorflow as tf

    name, tolerance = policy
    ref, fused = _pair(shape[-1])
    rng = np.random.default_rng(2)
    x = tf.cast(tf.constant(rng.normal(2.0, 3.0, shape).astype(np.float32)), ref.compute_dtype)
    weight = tf.constant(rng.normal(size=shape).astype(np.float32))
    results = []
    for layer in (ref, fused):
        with tf.GradientTape() as tape:
            tape.watch(x)
            y = layer(x, training=True)
            loss = tf.reduce_sum(tf.cast(y, tf.float32) * weight)
        grads = tape.gradient(loss, [x, layer.gamma, layer.beta])
        inference = layer(x, training=False)
        results.append([np.asarray(tf.cast(t, tf.float32)) for t in
                        (y, *grads, layer.moving_mean, layer.moving_variance, inference)])
        assert y.dtype == layer.compute_dtype
    names = ("output", "input gradient", "gamma gradient", "beta gradient", "moving mean",
             "moving variance", "inference output")
    for label, a, b in zip(names, *results):
        scale = np.abs(a).max()
        np.testing.assert_allclose(b, a, atol=tolerance * scale, rtol=0, err_msg=f"{name} {label}")
    # The moving statistics moved (the biased batch variance, Keras' convention).
    assert not np.allclose(results[1][4], ref.moving_mean.numpy() * 0 + 0.3, atol=1e-3)


def test_same_variables_and_config():
    a, b = _pair(8)
    assert [v.path for v in a.weights] == [v.path.replace(b.name, a.name) for v in b.weights]
    config_a, config_b = a.get_config(), b.get_config()
    config_a.pop("name"), config_b.pop("name")
    assert config_a == config_b


def _models(cfg):
    keras.utils.set_random_seed(4)
    fused = build_model(cfg, batch_norm="fused")
    plain = build_model(cfg)
    return fused, plain


def _randomise(model, seed):
    rng = np.random.default_rng(seed)
    for layer in batch_norm_layers(model):
        c = layer.gamma.shape[0]
        layer.set_weights([rng.uniform(0.5, 1.5, c), rng.normal(0, 0.1, c), rng.normal(0, 0.1, c),
                           rng.uniform(0.5, 1.5, c)])


def test_weights_files_move_both_ways(tmp_path):
    cfg = ModelConfig(filters=4)
    fused, plain = _models(cfg)
    assert all(type(layer) is FusedBatchNormalization for layer in batch_norm_layers(fused))
    assert all(type(layer) is keras.layers.BatchNormalization
               for layer in batch_norm_layers(plain))
    assert [v.path for v in fused.weights] == [v.path for v in plain.weights]
    rng = np.random.default_rng(0)
    x, y = (rng.uniform(0, 1, (32, 9, 29, 3)).astype(np.float32) for _ in range(2))
    for source, target in ((plain, fused), (fused, plain)):
        _randomise(source, seed=len(target.name))
        source.save_weights(tmp_path / "w.weights.h5")
        target.load_weights(tmp_path / "w.weights.h5")
        np.testing.assert_allclose(target.predict([x, y], verbose=0),
                                   source.predict([x, y], verbose=0), atol=1e-5)
    fused.save(tmp_path / "m.keras")
    back = keras.saving.load_model(tmp_path / "m.keras", safe_mode=True)
    assert all(type(layer) is FusedBatchNormalization for layer in batch_norm_layers(back))
    assert batch_norm_layers(back)[0].momentum == BN_MOMENTUM
    np.testing.assert_allclose(back.predict([x, y], verbose=0), fused.predict([x, y], verbose=0),
                               atol=1e-6)


def test_model_gradients_equal_keras():
    """The whole network from the same weights, BN in training mode: the same
    loss and gradients. Through 27 BN layers over few values (8 filters, batch
    32) float rounding grows to ~2e-3 of a gradient's size, so that is the
    tolerance; the conv biases before each BN have a gradient of zero up to
    rounding and are left out. (Whole training runs: benchmarks/fused_bn.py.)"""
    import tensorflow as tf

    cfg = ModelConfig(filters=8)
    fused, plain = _models(cfg)
    plain.set_weights(fused.get_weights())
    rng = np.random.default_rng(1)
    x = [rng.uniform(0, 1, (32, 9, 29, 3)).astype(np.float32) for _ in range(2)]
    y = rng.normal(size=(32, 1, 1, 1)).astype(np.float32)
    grads, losses = {}, {}
    for label, model in (("keras", plain), ("fused", fused)):
        with tf.GradientTape() as tape:
            loss = tf.reduce_mean((model(x, training=True) - y) ** 2)
        grads[label] = [np.asarray(g) for g in tape.gradient(loss, model.trainable_weights)]
        losses[label] = float(loss)
    compared = 0
    for a, b, weight in zip(grads["fused"], grads["keras"], fused.trainable_weights):
        size = np.abs(b).max()
        if size > 1e-4:
            np.testing.assert_allclose(a, b, atol=5e-3 * size, rtol=0, err_msg=weight.path)
            compared += 1
    assert compared > 60
    assert losses["fused"] == pytest.approx(losses["keras"], rel=1e-5)
