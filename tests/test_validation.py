"""Validation during training (validation.py): precise BN against a numpy
average, and through a resumed run."""

import shutil

import numpy as np
import pytest

from epi_orm_keras import cache


def test_recompute_batch_norm_equals_numpy_average():
    """Two Dense+BN blocks: the recomputed moving statistics are the plain
    means over batches of each BN input's batch mean and (biased) variance,
    the second BN's input normalised with batch statistics as in training."""
    import keras

    from epi_orm_keras.validation import recompute_batch_norm

    rng = np.random.default_rng(3)
    inp = keras.Input((4,))
    h = keras.layers.BatchNormalization(epsilon=1e-3, name="bn1")(keras.layers.Dense(3, name="d1")(inp))
    out = keras.layers.BatchNormalization(epsilon=1e-3, name="bn2")(keras.layers.Dense(2, name="d2")(h))
    model = keras.Model(inp, out)
    w1, b1 = model.get_layer("d1").get_weights()
    w2, b2 = model.get_layer("d2").get_weights()
    batches = [rng.normal(2.0, 3.0, (16, 4)).astype("float32") for _ in range(5)]
    recompute_batch_norm(model, iter(batches))

    stats1, stats2 = [], []
    for x in batches:
        z1 = x @ w1 + b1
        stats1.append((z1.mean(0), z1.var(0)))
        z2 = ((z1 - z1.mean(0)) / np.sqrt(z1.var(0) + 1e-3)) @ w2 + b2
        stats2.append((z2.mean(0), z2.var(0)))
    for name, stats in (("bn1", stats1), ("bn2", stats2)):
        layer = model.get_layer(name)
        np.testing.assert_allclose(keras.ops.convert_to_numpy(layer.moving_mean),
                                   np.mean([m for m, _ in stats], 0), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(keras.ops.convert_to_numpy(layer.moving_variance),
                                   np.mean([v for _, v in stats], 0), rtol=1e-4, atol=1e-5)
        assert layer.momentum == 0.99
    np.testing.assert_allclose(model.get_layer("d1").get_weights()[0], w1)
    with pytest.raises(ValueError, match="no batches"):
        recompute_batch_norm(model, [])


@pytest.mark.slow
def test_resume_with_new_learning_rate_and_precise_bn(tiny_run, tmp_path, tiny_config):
    """--resume --lr: the new rate applies from the resumed step, the log
    records both; the resumed run's saved config is its starting point; the
    saved BN statistics are the precise-BN average of the epoch's own batches."""
    import keras

    from epi_orm_keras.model import batch_norm_layers
    from epi_orm_keras.run_folder import read_log, read_run_config
    from epi_orm_keras.training import train
    from epi_orm_keras.validation import precise_batch_norm
    from epi_orm_keras.commands import train as train_cli

    run = tmp_path / "run"
    shutil.copytree(tiny_run[0], run)                  # 10 steps at lr 1e-3, epochs of 5
    cfg = tiny_config(run, 10)
    resumed = train_cli.resolve_config(train_cli.parse_args(
        ["--run-dir", str(run), "--resume", "--steps", "15", "--lr", "2e-4"]))
    assert resumed.data == cfg.data and resumed.model == cfg.model and resumed.batch_size == 8
    assert resumed.lr == 2e-4 and resumed.total_steps == 15
    lines = []
    train(resumed, resume=True, log=lines.append, verbose=0)
    assert "learning rate 0.001 -> 0.0002 from step 10" in lines
    assert read_run_config(run).lr == 2e-4
    lrs = [float(r["lr"]) for r in read_log(run / "log.csv")]
    assert lrs == pytest.approx([1e-3, 1e-3, 2e-4], rel=1e-6)
    model = keras.saving.load_model(max(run.glob("ckpt-*")) / "model.keras")
    assert float(keras.ops.convert_to_numpy(model.optimizer.learning_rate)) == pytest.approx(2e-4)
    loaded = cache.load_cache(run / "cache.h5", "top-first")
    train_sources = loaded.train
    bn = batch_norm_layers(model)
    saved = [keras.ops.convert_to_numpy(layer.moving_variance) for layer in bn]
    precise_batch_norm(model, train_sources, 2, 8, seed=0, first_step=2 * 2)   # epoch index 2
    for layer, before in zip(bn, saved):
        np.testing.assert_allclose(keras.ops.convert_to_numpy(layer.moving_variance), before,
                                   rtol=1e-5, err_msg=layer.name)
