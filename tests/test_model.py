import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import keras
import numpy as np
import pytest

from epi_orm_keras.config import ModelConfig
from epi_orm_keras.layers import OrientedRelation
from epi_orm_keras.model import EPIORM, build_model, weighted_layer_names
from epi_orm_keras.weights import WeightsError, load_legacy_weights, load_model_file

from keras2_layout import write_keras2_file
from model_inputs import random_inputs as _random_inputs
from model_inputs import randomise_bn as _randomise_bn

HERE = Path(__file__).parent

# The complete list of weighted layers of the authors' define_epi,
# our residual BN names standing for Keras-2's batch_normalization_1..12.
def _original_weighted_names():
    names = []
    for b, inp, s2 in (("1", "input_x", "S2_1_"), ("2", "input_y", "S2_2_")):
        names += [f"ORM_1x1_1_{inp}", f"ORM_1x1_2_{inp}"]
        names += [f"{s2}c10_new", f"{s2}c2_0", f"{s2}BN0"]
        for i in (1, 2, 3):
            names += [f"{s2}c1{i}", f"{s2}c2_{i}", f"{s2}BN{i}"]
        for i in (1, 2, 3):
            names += [f"{inp}cov_mid_c{2 * i - 1}", f"{inp}cov_mid_c{2 * i}", f"{inp}BN_mid_{i}"]
        names += [f"ORM_1x1_1_{inp}_mid", f"ORM_1x1_2_{inp}_mid", f"res{b}_1x1_new"]
        for i in range(1, 7):
            names += [f"res{b}_c{2 * i - 1}", f"res{b}_c{2 * i}", f"res{b}_BN{i}"]
    return names + ["s3_last_c5", "s3_last_c6", "S3_BN_last_3", "S3_c21", "loss_output"]


ORIGINAL_WEIGHTED = _original_weighted_names()


# ----------------------------------------------------------------------- ORM

def _orm_reference(x, u, v, crop):
    b, h, w, f = u.shape
    uf, vf = u.reshape(b, h * w, f), v.reshape(b, h * w, f)
    relation = np.einsum("bpf,bqf->bpq", uf, vf)                      # F3 (h*w, h*w)
    if crop:
        rows = relation[:, (h // 2) * w:(h // 2) * w + w, :]          # centre-row crop (w, h*w)
        f4 = rows.transpose(0, 2, 1).reshape(b, h, w, w)
    else:
        f4 = relation.reshape(b, h, w, h * w)
    return np.concatenate([x, np.maximum(f4, 0)], axis=-1)


@pytest.mark.parametrize("crop,h,w,c", [(True, 9, 29, 3), (False, 1, 15, 128), (True, 5, 7, 4)])
def test_orm_matches_numpy_reference(crop, h, w, c, rng):
    x = rng.standard_normal((3, h, w, c)).astype(np.float32)
    u = rng.standard_normal((3, h, w, 16)).astype(np.float32)
    v = rng.standard_normal((3, h, w, 16)).astype(np.float32)
    layer = OrientedRelation(crop_centre_row=crop)
    out = keras.ops.convert_to_numpy(layer([x, u, v]))
    ref = _orm_reference(x, u, v, crop)
    assert out.shape == ref.shape == layer.compute_output_shape([x.shape, u.shape, v.shape])
    np.testing.assert_allclose(out, ref, atol=1e-5, rtol=1e-5)


def test_orm_config_round_trip():
    layer = OrientedRelation(crop_centre_row=False, name="ORM_t")
    clone = OrientedRelation.from_config(layer.get_config())
    assert clone.crop_centre_row is False and clone.name == "ORM_t"


# --------------------------------------------------------------- topology

def test_parameter_count_and_names():
    model = build_model()
    assert model.count_params() == 2_387_201
    assert sorted(weighted_layer_names(model)) == sorted(ORIGINAL_WEIGHTED)
    assert len(ORIGINAL_WEIGHTED) == 93
    assert [i.name for i in model.inputs] == ["input_x", "input_y"]
    assert tuple(model.output.shape) == (None, 1, 1, 1)
    assert model.get_layer("S3_c21").filters == 256
    assert model.get_layer("S2_1_c10_new").kernel.shape == (2, 2, 32, 128)
    assert model.get_layer("res1_1x1_new").kernel.shape == (1, 1, 143, 128)
    init = model.get_layer("ORM_1x1_1_input_x").kernel_initializer
    assert isinstance(init, keras.initializers.TruncatedNormal) and init.stddev == 0.05


def test_intermediate_shapes():
    model = build_model()
    shapes = {name: tuple(model.get_layer(name).output.shape[1:]) for name in
              ("ORM_input_x", "S2_1_relu2_3", "input_xrelu_mid_6", "ORM_input_x_mid",
               "res1_add6", "mid_merged")}
    assert shapes == {"ORM_input_x": (9, 29, 32), "S2_1_relu2_3": (1, 21, 128),
                      "input_xrelu_mid_6": (1, 15, 128), "ORM_input_x_mid": (1, 15, 143),
                      "res1_add6": (1, 3, 128), "mid_merged": (1, 3, 256)}


def test_filters_from_config():
    model = build_model(ModelConfig(filters=16))
    assert tuple(model.get_layer("ORM_input_x_mid").output.shape[1:]) == (1, 15, 31)
    assert model.get_layer("S3_c21").filters == 32


def test_baseline_without_orm():
    model = build_model(ModelConfig(use_orm=False))
    names = weighted_layer_names(model)
    assert not [n for n in names if n.startswith("ORM_")]
    assert model.get_layer("S2_1_c10_new").kernel.shape == (2, 2, 3, 128)
    assert model.get_layer("res1_1x1_new").kernel.shape == (1, 1, 128, 128)
    # 2,387,201 minus the ORM convs (2*(1024+33024)) and the wider inputs.
    assert model.count_params() == 2_387_201 - 2 * (1024 + 33024) - 2 * (4 * 29 * 128 + 15 * 128)


@pytest.mark.slow
def test_three_output_variant():
    model = build_model(ModelConfig(aux_heads=True))
    assert [tuple(o.shape[1:]) for o in model.outputs] == [(9, 25, 1), (9, 25, 1), (1, 1, 1)]
    for name in ("S3_c_1_last", "S3_c2_last", "S_3_BN_last", "S1_last_c1", "S1_last_c2",
                 "S3_c1_last_new", "S3_c2_last_", "S_3_BN_last_", "S2_last_c1", "S2_last_c2"):
        assert model.get_layer(name).weights
    x, y = _random_inputs(2)
    plain = build_model()
    for layer in plain.layers:
        if layer.weights:
            layer.set_weights(model.get_layer(layer.name).get_weights())
    np.testing.assert_allclose(model.predict([x, y], verbose=0)[2], plain.predict([x, y], verbose=0),
                               atol=1e-6)


def test_bad_config_error_shows_values():
    with pytest.raises(ValueError, match="n_views=9, patch_width=31.*end at 1x3"):
        ModelConfig(patch_width=31)


def test_config_dict_round_trip():
    cfg = ModelConfig(filters=8, use_orm=False)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown ModelConfig fields \\['bogus'\\]"):
        ModelConfig.from_dict({"bogus": 1})


# ------------------------------------------------------------------ saving

@pytest.mark.slow
def test_model_get_config_round_trip(tmp_path):
    """get_config holds every hyper-parameter: a non-default architecture
    (ModelConfig(mid_blocks=4, res_blocks=5) used to come back as 3/6) survives
    get_config, serialisation and a .keras file, and folds for inference."""
    from epi_orm_keras.inference import inference_model
    from epi_orm_keras.model import EPIORM

    cfg = ModelConfig(filters=8, mid_blocks=4, res_blocks=5, use_orm=False)
    model = build_model(cfg, batch_norm={"S3_BN_last_3": "frozen"})
    assert model.get_config() == {"name": "epi_orm", "trainable": True, **cfg.to_dict(),
                                  "batch_norm": {"S3_BN_last_3": "frozen"}, "dtype": "float32"}
    clone = EPIORM.from_config(model.get_config())
    revived = keras.saving.deserialize_keras_object(keras.saving.serialize_keras_object(model))
    model.save(tmp_path / "m.keras")
    loaded = keras.saving.load_model(tmp_path / "m.keras", safe_mode=True)
    x, y = _random_inputs()
    ref = model.predict([x, y], verbose=0)
    for other in (clone, revived, loaded):
        assert isinstance(other, EPIORM) and other.model_config == cfg
        assert [layer.name for layer in other.layers] == [layer.name for layer in model.layers]
        other.set_weights(model.get_weights())
        np.testing.assert_array_equal(other.predict([x, y], verbose=0), ref)
    folded = inference_model(loaded)
    assert folded.model_config == cfg
    np.testing.assert_allclose(folded.predict([x, y], verbose=0), ref, atol=1e-5)


@pytest.mark.slow
def test_keras_and_weights_h5_round_trip(tmp_path):
    model = build_model(ModelConfig(filters=8))
    _randomise_bn(model)
    x, y = _random_inputs()
    ref = model.predict([x, y], verbose=0)
    model.save(tmp_path / "m.keras")
    loaded = keras.saving.load_model(tmp_path / "m.keras", safe_mode=True)
    np.testing.assert_array_equal(loaded.predict([x, y], verbose=0), ref)
    model.save_weights(tmp_path / "m.weights.h5")
    other = build_model(ModelConfig(filters=8))
    other.load_weights(tmp_path / "m.weights.h5")
    np.testing.assert_array_equal(other.predict([x, y], verbose=0), ref)


# ------------------------------------------------------------ legacy files

@pytest.fixture(scope="module")
def source_model():
    model = build_model(ModelConfig(aux_heads=True))
    _randomise_bn(model, seed=3)
    return model


@pytest.mark.slow
@pytest.mark.parametrize("full_model", [True, False])
def test_legacy_file_loads_and_reproduces(tmp_path, source_model, full_model):
    path = tmp_path / "model.hdf5"
    write_keras2_file(path, source_model, full_model=full_model)
    target = build_model()
    report = load_legacy_weights(target, path)
    x, y = _random_inputs()
    np.testing.assert_allclose(target.predict([x, y], verbose=0),
                               source_model.predict([x, y], verbose=0)[2], atol=1e-5)
    assert len(report.loaded) == 93 and report.keras_version == "2.2.4"
    assert sorted(report.unused) == sorted(
        ["S3_c_1_last", "S3_c2_last", "S_3_BN_last", "S1_last_c1", "S1_last_c2",
         "S3_c1_last_new", "S3_c2_last_", "S_3_BN_last_", "S2_last_c1", "S2_last_c2"])
    # Three-output target uses everything.
    full = build_model(ModelConfig(aux_heads=True))
    assert load_legacy_weights(full, path).unused == []
    out = full.predict([x, y], verbose=0)
    np.testing.assert_allclose(out[0], source_model.predict([x, y], verbose=0)[0], atol=1e-5)


def test_legacy_bn_order_matters(tmp_path, source_model):
    """Swapping two auto-named BN groups changes predictions: the order is used."""
    import h5py

    path = tmp_path / "model.hdf5"
    write_keras2_file(path, source_model)
    with h5py.File(path, "a") as f:
        g = f["model_weights"]
        g["batch_normalization_1/batch_normalization_1/gamma:0"][...] *= 3.0
    target = build_model()
    load_legacy_weights(target, path)
    gamma = target.get_layer("res1_BN1").get_weights()[0]
    np.testing.assert_allclose(gamma, 3 * source_model.get_layer("res1_BN1").get_weights()[0])


def test_legacy_file_with_wrong_shape_or_missing_layer(tmp_path, source_model):
    bad_shape = tmp_path / "shape.hdf5"
    write_keras2_file(bad_shape, source_model, reshape={"s3_last_c6": (1, 2, 128, 64)})
    with pytest.raises(WeightsError, match=r"(?s)shape\.hdf5.*shape mismatch for s3_last_c6/kernel: "
                                           r"file \(1, 2, 128, 64\), model \(1, 2, 128, 128\)"):
        load_legacy_weights(build_model(), bad_shape)
    missing = tmp_path / "missing.hdf5"
    write_keras2_file(missing, source_model, drop=("S2_2_c12", "res2_BN4"))
    with pytest.raises(WeightsError) as info:
        load_legacy_weights(build_model(), missing)
    message = str(info.value)
    assert "missing layer 'S2_2_c12'" in message
    assert "expected 12 auto-named residual BatchNormalization layers, found 11" in message


def test_load_model_file_dispatch(tmp_path, source_model):
    legacy = tmp_path / "model.hdf5"
    write_keras2_file(legacy, source_model)
    report = []
    model = load_model_file(legacy, report=report.append)
    cfg = model.model_config
    report = report[0] if report else None
    assert report is not None and cfg == ModelConfig(input_y_order="bottom-first")
    assert report.bn_matching == "auto-name order"      # the helper's file has no graph
    small = build_model(ModelConfig(filters=8))
    small.save_weights(tmp_path / "small.weights.h5")
    with pytest.raises(WeightsError, match=r"small\.weights\.h5: an HDF5 file without the "
                                           r"Keras-2 layout"):
        load_model_file(tmp_path / "small.weights.h5")
    small.save(tmp_path / "small.keras")
    report = []
    model = load_model_file(tmp_path / "small.keras", report=report.append)
    cfg = model.model_config
    report = report[0] if report else None
    assert report is None and cfg == ModelConfig(filters=8) and model.count_params() == \
        small.count_params()
    with pytest.raises(WeightsError, match="not found"):
        load_model_file(tmp_path / "none.hdf5")


# ---------------------------------------------------------------- backends

def _backend_available(name):
    return importlib.util.find_spec({"tensorflow": "tensorflow", "jax": "jax",
                                     "torch": "torch"}[name]) is not None


INSTALL_HINT = {"jax": "pip install -r requirements-dev.txt",
                "torch": "the CPU build: pip install torch --index-url "
                         "https://download.pytorch.org/whl/cpu (README)"}


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["jax", "torch"])
def test_backends_agree(tmp_path, backend):
    """Inference, one training step (BN in training mode) and inference after
    it agree between TensorFlow (this process) and JAX / PyTorch (a subprocess);
    JAX's runs with TensorFlow unimportable, as on a JAX-only GPU machine."""
    if not _backend_available(backend):
        pytest.skip(f"{backend} is not installed ({INSTALL_HINT[backend]})")
    path = [str(HERE.parent)]
    if backend == "jax":
        block = tmp_path / "site" / "sitecustomize.py"
        block.parent.mkdir()
        block.write_text(
            "import importlib.abc, sys\n"
            "class Block(importlib.abc.MetaPathFinder):\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name.split('.')[0] == 'tensorflow':\n"
            "            raise ImportError('tensorflow blocked')\n"
            "sys.meta_path.insert(0, Block())\n")
        path.insert(0, str(block.parent))
    model = build_model(ModelConfig(filters=32))
    _randomise_bn(model, seed=5)
    # Widen the output spread so that atol 1e-4 compares input-dependent values.
    head = model.get_layer("loss_output")
    head.set_weights([head.get_weights()[0] * 30, head.get_weights()[1]])
    model.save_weights(tmp_path / "w.weights.h5")
    x, y = _random_inputs(16, seed=9)
    labels = np.random.default_rng(9).normal(size=(16, 1, 1, 1)).astype(np.float32)
    np.savez(tmp_path / "in.npz", x=x, y=y, labels=labels)
    args = [str(tmp_path / "w.weights.h5"), str(tmp_path / "in.npz")]
    env = dict(os.environ, KERAS_BACKEND=backend, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join(path + [os.environ.get("PYTHONPATH", "")]))
    # The other backend starts first so that it runs beside this one.
    proc = subprocess.Popen([sys.executable, str(HERE / "backend_predict.py"), *args,
                             str(tmp_path / f"{backend}.npz"), "32"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sys.path.insert(0, str(HERE))
    try:
        import backend_predict
    finally:
        sys.path.remove(str(HERE))
    backend_predict.main(args + [str(tmp_path / "tensorflow.npz"), "32"])
    reference = dict(np.load(tmp_path / "tensorflow.npz"))
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr[-3000:]
    assert stdout.strip().splitlines()[-2:] == ["steps 2", backend]
    got = dict(np.load(tmp_path / f"{backend}.npz"))
    np.testing.assert_allclose(got["pred"], reference["pred"], atol=1e-4)
    assert got["loss"] == pytest.approx(float(reference["loss"]), rel=1e-4)
    np.testing.assert_allclose(got["pred_after"], reference["pred_after"],
                               atol=1e-4 * np.abs(reference["pred_after"]).max())
    assert np.std(reference["pred"]) > 3e-3  # not a degenerate constant output
    assert np.abs(reference["pred_after"] - reference["pred"]).max() > 1e-2   # the step moved it


# ------------------------------------------------------------- BN folding


def test_dtype_policy_is_the_models_and_travels_in_its_config():
    """EPIORM(dtype=...) builds every layer in that policy (the output layer
    float32) without touching the global one; get_config carries it; a config
    written before it did (no "dtype") builds in the policy of its scope."""
    from epi_orm_keras.plan import dtype_policy_scope

    model = build_model(ModelConfig(filters=4), dtype="mixed_bfloat16")
    assert keras.config.dtype_policy().name == "float32"
    assert model.policy == "mixed_bfloat16" and model.get_config()["dtype"] == "mixed_bfloat16"
    assert {layer.compute_dtype for layer in model.layers if layer.weights and
            layer.name != "loss_output"} == {"bfloat16"}
    assert model.get_layer("loss_output").compute_dtype == "float32"
    again = EPIORM.from_config(model.get_config())
    assert again.get_layer("S3_c21").compute_dtype == "bfloat16"
    old = {k: v for k, v in model.get_config().items() if k != "dtype"}
    assert EPIORM.from_config(old).policy == "float32"
    with dtype_policy_scope("mixed_bfloat16"):
        assert EPIORM.from_config(old).policy == "mixed_bfloat16"
    assert keras.config.dtype_policy().name == "float32"
