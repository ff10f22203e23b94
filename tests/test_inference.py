"""The one prediction path (inference.py): full maps equal direct patches,
bf16 and padding, the median over the symmetries, BN folding."""

import dataclasses
import time

import keras
from model_inputs import random_inputs as _random_inputs
from model_inputs import randomise_bn as _randomise_bn
import numpy as np
import pytest

from epi_orm_keras.config import PatchConfig
from epi_orm_keras import epi, formats
from epi_orm_keras.config import ModelConfig
from epi_orm_keras.model import build_model, weighted_layer_names


@pytest.mark.slow
def test_prediction_equals_direct_patches(small_weights, synthetic_small, tmp_path):
    from epi_orm_keras import evaluation
    from epi_orm_keras.weights import load_model_file

    model = load_model_file(small_weights)

    cfg = model.model_config
    assert cfg == ModelConfig(filters=4)
    start = time.perf_counter()
    result = evaluation.evaluate_light_field(model, synthetic_small, tmp_path, batch_size=256,
                                             progress=False)
    elapsed = time.perf_counter() - start
    disp = result.disparity
    assert disp.shape == (96, 128) and np.isfinite(disp).all()
    stacks = epi.stacks_from_light_field(synthetic_small, PatchConfig())
    ys = np.array([0, 0, 95, 50, 13, 95])
    xs = np.array([0, 127, 0, 64, 2, 127])
    px, py = epi.cut_patch_pairs(stacks, ys, xs)
    direct = model.predict([px, py], verbose=0).reshape(-1)
    np.testing.assert_allclose(disp[ys, xs], direct, atol=1e-5)
    assert len(np.unique(disp)) > 1000  # pixel-dependent, not a constant
    back = formats.read_pfm(tmp_path / "disp_maps" / f"{synthetic_small.name}.pfm")
    np.testing.assert_array_equal(back, disp)
    # The runtime file is the prediction's time: within the call's, as a float with 6 decimals.
    text = (tmp_path / "runtimes" / f"{synthetic_small.name}.txt").read_text()
    assert text == f"{result.runtime_s:.6f}\n" and 0 < result.runtime_s <= elapsed
    record = result.to_json()
    assert record["tta"] is None and record["shape"] == [96, 128] and "disparity" not in record


@pytest.mark.slow
@pytest.mark.parametrize("fold", [True, False])
def test_bf16_inference_model_keeps_weights(small_weights, synthetic_small, fold):
    import keras

    from epi_orm_keras import inference
    from epi_orm_keras.weights import load_model_file

    model = load_model_file(small_weights)
    fast = inference.inference_model(model, fold=fold, dtype="mixed_bfloat16")
    assert keras.config.dtype_policy().name == "float32"         # per model, not global
    assert fast.policy == "mixed_bfloat16" and model.policy == "float32"
    bn = [layer.name for layer in fast.layers if isinstance(layer, keras.layers.BatchNormalization)]
    assert bn == (["S3_BN_last_3"] if fold else [
        layer.name for layer in model.layers if isinstance(layer, keras.layers.BatchNormalization)])
    assert len(bn) == (1 if fold else 27)
    stacks = epi.stacks_from_light_field(synthetic_small, PatchConfig())
    px, py = epi.cut_patch_pairs(stacks, np.arange(40, 60), np.arange(50, 70))
    a = model.predict([px, py], verbose=0)
    b = fast.predict([px, py], verbose=0)
    assert fast.get_layer("S3_c21").compute_dtype == "bfloat16"
    np.testing.assert_allclose(a, b, atol=0.05 * np.abs(a).max() + 1e-3)


def test_predict_patches_pads_the_last_batch(small_weights, synthetic_small):
    from epi_orm_keras import inference
    from epi_orm_keras.weights import load_model_file

    model = load_model_file(small_weights)
    stacks = epi.stacks_from_light_field(synthetic_small, PatchConfig())
    ys, xs = np.arange(7, 30), np.arange(11, 34)          # 23 pixels: batches 8, 8, 7
    px, py = epi.cut_patch_pairs(stacks, ys, xs)
    got = inference.predict_patches(model, px, py, batch_size=8)
    want = model.predict([px, py], verbose=0).reshape(-1)
    assert got.shape == (23,) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-5)


@pytest.mark.slow
def test_tta_is_the_median_over_the_symmetries_in_either_view_order(spread_weights,
                                                                     synthetic_small):
    """predict_patches(symmetries=...): a row per symmetric copy, against the
    model's predictions on each symmetric pair (their median is --tta's); a bottom-first input_y is turned to
    the training order for the symmetries and back for the model."""
    from epi_orm_keras import inference, symmetry
    from epi_orm_keras.weights import load_model_file

    model = load_model_file(spread_weights)
    stacks = epi.stacks_from_light_field(synthetic_small, PatchConfig())
    ys, xs = np.arange(5, 28), np.arange(40, 63)          # 23 pixels: batches 16, 7
    px, py = epi.cut_patch_pairs(stacks, ys, xs)

    def plain(x, y):
        return model.predict([x, y], verbose=0).reshape(-1).astype(np.float64)

    singles = [plain(*symmetry.apply_symmetry(px, py, s)) for s in symmetry.SYMMETRIES]
    copies = inference.predict_patches(model, px, py, 16, symmetry.SYMMETRIES)
    np.testing.assert_allclose(copies, singles, atol=1e-5)
    got = np.median(copies, axis=0)
    assert np.abs(got - np.mean(singles, axis=0)).max() > 1e-4         # not the mean
    assert np.abs(np.subtract(singles[1:], singles[0])).mean() > 1e-3  # 100x the tolerance
    only = inference.predict_patches(model, px, py, 16, symmetry.SYMMETRIES[:1])
    np.testing.assert_allclose(only[0], inference.predict_patches(model, px, py, 16), atol=1e-6)

    bottom = dataclasses.replace(stacks, input_y_order="bottom-first")
    bx, by = epi.cut_patch_pairs(bottom, ys, xs)
    np.testing.assert_array_equal(by, py[:, ::-1])
    want = np.median([plain(a, b[:, ::-1]) for a, b in
                    (symmetry.apply_symmetry(px, py, s) for s in symmetry.SYMMETRIES)], axis=0)
    bottom_model = type(model).from_config({**model.get_config(), "input_y_order": "bottom-first"})
    bottom_model.set_weights(model.get_weights())
    got = np.median(inference.predict_patches(bottom_model, bx, by, 16, symmetry.SYMMETRIES), 0)
    np.testing.assert_allclose(got, want, atol=1e-5)
    with pytest.raises(ValueError, match=r"got \[\(True, True\)\]"):
        inference.predict_patches(model, px, py, 16, [(True, True)])
    with pytest.raises(ValueError, match="got \\[\\]"):
        inference.predict_patches(model, px, py, 16, [])


@pytest.mark.slow
@pytest.mark.parametrize("aux", [False, True])
def test_fold_batch_norm_same_predictions(aux):
    from epi_orm_keras.inference import fold_batch_norm
    from epi_orm_keras.model import has_batch_norm

    keras.utils.set_random_seed(5)
    cfg = ModelConfig(filters=8, aux_heads=aux)
    model = build_model(cfg)
    _randomise_bn(model, seed=1)
    folded = fold_batch_norm(model)
    assert has_batch_norm(model) and not has_batch_norm(folded)
    bn_names = {layer.name for layer in model.layers
                if isinstance(layer, keras.layers.BatchNormalization)}
    assert len(bn_names) == 2 * (cfg.layer2_blocks + cfg.mid_blocks + cfg.res_blocks) + 1 + 2 * aux
    assert weighted_layer_names(folded) == [n for n in weighted_layer_names(model)
                                            if n not in bn_names]
    x, y = _random_inputs(16, seed=2)
    want, got = model.predict([x, y], verbose=0), folded.predict([x, y], verbose=0)
    for a, b in zip(want if aux else [want], got if aux else [got]):
        assert np.abs(a).max() > 1e-3
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5)


def test_fold_batch_norm_hand_computed():
    """One conv block: folded kernel and bias equal gamma / sqrt(var + eps) times
    the conv's, shifted by beta - mean * scale (hand-computed numbers)."""
    from epi_orm_keras.inference import fold_batch_norm
    from epi_orm_keras.model import BN_EPSILON

    keras.utils.set_random_seed(0)
    model = build_model(ModelConfig(filters=8))
    bn = model.get_layer("S3_BN_last_3")
    gamma = np.full(8, 2.0, np.float32)
    beta = np.arange(8, dtype=np.float32)
    mean = np.full(8, 0.5, np.float32)
    var = np.full(8, 4.0 - BN_EPSILON, np.float32)          # sqrt(var + eps) = 2
    bn.set_weights([gamma, beta, mean, var])
    conv = model.get_layer("s3_last_c6")
    kernel, bias = conv.get_weights()
    folded = fold_batch_norm(model).get_layer("s3_last_c6").get_weights()
    np.testing.assert_allclose(folded[0], kernel * 1.0, rtol=1e-6)  # scale 2 / 2 = 1
    np.testing.assert_allclose(folded[1], bias - 0.5 + beta, rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_fold_batch_norm_bf16_keeps_the_output_bn():
    from epi_orm_keras.inference import OUTPUT_BN_NAMES, fold_batch_norm
    from epi_orm_keras.model import has_batch_norm

    keras.utils.set_random_seed(6)
    model = build_model(ModelConfig(filters=8))
    _randomise_bn(model, seed=3)
    fast = fold_batch_norm(model, dtype="mixed_bfloat16")
    full = fold_batch_norm(model, keep=[], dtype="mixed_bfloat16")
    kept = [layer.name for layer in fast.layers
            if isinstance(layer, keras.layers.BatchNormalization)]
    assert kept == ["S3_BN_last_3"] and kept[0] in OUTPUT_BN_NAMES and not has_batch_norm(full)
    np.testing.assert_array_equal(fast.get_layer("S3_BN_last_3").get_weights()[2],
                                  model.get_layer("S3_BN_last_3").get_weights()[2])
    x, y = _random_inputs(16, seed=4)
    want = model.predict([x, y], verbose=0)
    for folded in (fast, full):
        assert folded.get_layer("S2_1_c2_0").compute_dtype == "bfloat16"
        np.testing.assert_allclose(folded.predict([x, y], verbose=0), want,
                                   atol=0.05 * np.abs(want).max())
    with pytest.raises(ValueError, match="no_such_bn"):
        fold_batch_norm(model, keep=["no_such_bn"])
