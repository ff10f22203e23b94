"""The loader against a file written by real Keras 2 from the authors' own
``define_epi`` (three-output form, like the released EPI_test/model.hdf5), and
the patch layouts against the patches stored beside it.

The fixture folder sits beside the HCI data (``$EPI_ORM_DATA/../keras2_reference``):
``original_define_epi_3out.hdf5`` (tf.keras auto-names: ``sequential``,
``batch_normalization``, then ``_1`` ...) and ``original_define_epi_3out_cotton.npz``
(517 cotton pixels: patches in both ``input_y`` layouts and the original
model's three outputs on each).
"""

from __future__ import annotations

import dataclasses
import re
import shutil

import h5py
import numpy as np
import pytest

from epi_orm_keras import epi
from epi_orm_keras.config import ModelConfig
from epi_orm_keras.model import AUX_HEAD_NAMES, build_model
from epi_orm_keras.weights import WeightsError, load_legacy_weights, load_model_file

FILE = "original_define_epi_3out.hdf5"
OUTPUTS = "original_define_epi_3out_cotton.npz"
LAYOUTS = {"top-first": "train", "bottom-first": "test"}


@pytest.fixture(scope="module")
def reference(data_dir):
    folder = data_dir.parent / "keras2_reference"
    if not (folder / FILE).is_file():
        pytest.skip(f"needs the Keras-2 reference file at {folder / FILE}")
    return folder


@pytest.fixture(scope="module")
def stored(reference):
    with np.load(reference / OUTPUTS) as data:
        return {key: data[key] for key in data.files}


@pytest.fixture(scope="module")
def loaded(reference):
    """The reference file in the one-output model, via load_model_file:
    (model, its config, the load report)."""
    reports = []
    model = load_model_file(reference / FILE, report=reports.append)
    return model, model.model_config, reports[0]


def _aux_weighted_names():
    """The auxiliary heads' layers that hold weights (convolutions and BN)."""
    return sorted(name for names in AUX_HEAD_NAMES.values() for name in names
                  if "relu" not in name)


@pytest.mark.slow
def test_loads_into_one_output_model_and_reports_aux_layers(loaded, stored):
    model, cfg, report = loaded
    assert cfg == ModelConfig(input_y_order="bottom-first")   # Keras-2 file: test-script layout
    assert report.keras_version == "2.21.0" and report.bn_matching == "graph"
    assert len(report.loaded) == 93
    assert sorted(report.unused) == _aux_weighted_names()
    for order, layout in LAYOUTS.items():
        pred = model.predict([stored["input_x"], stored[f"input_y_{layout}_layout"]],
                             batch_size=256, verbose=0)
        want = stored[f"pred_{layout}_layout_2"]
        assert pred.shape == want.shape == (517, 1, 1, 1)
        np.testing.assert_allclose(pred, want, atol=5e-4, rtol=0)


@pytest.mark.slow
def test_loads_into_three_output_model(reference, stored):
    cfg = ModelConfig(aux_heads=True)
    model = build_model(cfg)
    report = load_legacy_weights(model, reference / FILE, cfg)
    assert report.unused == [] and len(report.loaded) == 103
    for layout in LAYOUTS.values():
        preds = model.predict([stored["input_x"], stored[f"input_y_{layout}_layout"]],
                              batch_size=256, verbose=0)
        for k, tolerance in ((0, 1e-5), (1, 1e-5), (2, 5e-4)):
            np.testing.assert_allclose(preds[k], stored[f"pred_{layout}_layout_{k}"],
                                       atol=tolerance, rtol=0)
    # The layouts really differ for this network: the order matters.
    gap = np.abs(stored["pred_train_layout_2"] - stored["pred_test_layout_2"]).max()
    assert gap > 0.05


def test_patch_cutter_reproduces_both_layouts_bit_for_bit(cotton, stored, loaded):
    _, cfg, _ = loaded
    ys, xs = stored["pixels"][:, 0], stored["pixels"][:, 1]
    assert stored["input_y_test_layout"].shape == (517, 9, 29, 3)
    for order, layout in LAYOUTS.items():
        stacks = epi.stacks_from_light_field(cotton, dataclasses.replace(cfg.patch,
                                                                         input_y_order=order))
        px, py = epi.cut_patch_pairs(stacks, ys, xs)
        np.testing.assert_array_equal(px, stored["input_x"])
        np.testing.assert_array_equal(py, stored[f"input_y_{layout}_layout"])
        other = stored[f"input_y_{LAYOUTS['top-first' if order == 'bottom-first' else 'bottom-first']}_layout"]
        assert not np.array_equal(py, other)


# --------------------------------------------------------------- file variants

def _layer_names(root):
    return [n.decode() if isinstance(n, bytes) else n for n in root.attrs["layer_names"]]


def _rename_groups(path, mapping, rename_inner=True):
    """Rename top-level layer groups (and, for plain layers, the inner group and
    weight names) of a Keras-2 file in place; the model_config is rewritten too."""
    with h5py.File(path, "a") as f:
        root = f["model_weights"]
        names = _layer_names(root)
        for old, new in mapping.items():
            root.move(old, f"__tmp__{new}")
        for old, new in mapping.items():
            root.move(f"__tmp__{new}", new)
            group = root[new]
            if rename_inner and old in group:
                group.move(old, new)
                group.attrs["weight_names"] = np.array(
                    [(n.decode() if isinstance(n, bytes) else n).replace(f"{old}/", f"{new}/", 1)
                     .encode() for n in group.attrs["weight_names"]], dtype="S")
        root.attrs["layer_names"] = np.array([mapping.get(n, n).encode() for n in names], dtype="S")
        if "model_config" in f.attrs:
            text = f.attrs["model_config"]
            text = text.decode() if isinstance(text, bytes) else text
            text = re.sub(r'"([A-Za-z0-9_]+)"', lambda m: f'"{mapping.get(m.group(1), m.group(1))}"',
                          text)
            f.attrs["model_config"] = text.encode()


def _one_based(name):
    m = re.fullmatch(r"batch_normalization(?:_(\d+))?", name)
    return f"batch_normalization_{int(m.group(1) or 0) + 1}"


def _weights_of(model):
    return {v.path: np.asarray(v) for v in model.weights}


@pytest.fixture(scope="module")
def reference_weights(loaded):
    return _weights_of(loaded[0])


def test_keras_2_2_names_and_any_sequential_names(reference, tmp_path, reference_weights):
    """Keras 2.2/2.3 names the same layers 1-based; group names are free."""
    path = tmp_path / "keras22.hdf5"
    shutil.copy(reference / FILE, path)
    with h5py.File(path, "r") as f:
        bns = [n for n in _layer_names(f["model_weights"]) if n.startswith("batch_normalization")]
    assert len(bns) == 12 and "batch_normalization" in bns
    mapping = {name: _one_based(name) for name in bns}
    mapping.update({"sequential": "sequential_1", "sequential_1": "sequential_2",
                    "sequential_2": "sequential_3", "sequential_3": "sequential_4"})
    _rename_groups(path, mapping)
    report = []
    model = load_model_file(path, report=report.append)
    report = report[0] if report else None
    assert report.bn_matching == "graph"
    got = _weights_of(model)
    for key, value in reference_weights.items():
        np.testing.assert_array_equal(got[key], value)
    # Arbitrary Sequential group names: weights carry the inner layer names.
    _rename_groups(path, {"sequential_1": "layer2_x", "sequential_4": "whatever"})
    model = load_model_file(path)
    for key, value in _weights_of(model).items():
        np.testing.assert_array_equal(value, reference_weights[key])


def test_without_model_config_bn_matched_by_auto_name_number(reference, tmp_path,
                                                             reference_weights):
    for one_based in (False, True):
        path = tmp_path / f"noconfig{int(one_based)}.hdf5"
        shutil.copy(reference / FILE, path)
        with h5py.File(path, "a") as f:
            bns = [n for n in _layer_names(f["model_weights"])
                   if n.startswith("batch_normalization")]
        if one_based:
            _rename_groups(path, {name: _one_based(name) for name in bns})
        with h5py.File(path, "a") as f:
            del f.attrs["model_config"]
        report = []
        model = load_model_file(path, report=report.append)
        report = report[0] if report else None
        assert report.bn_matching == "auto-name order"
        for key, value in _weights_of(model).items():
            np.testing.assert_array_equal(value, reference_weights[key])


def test_strict_missing_bn_and_nothing_assigned(reference, tmp_path):
    path = tmp_path / "missing.hdf5"
    shutil.copy(reference / FILE, path)
    with h5py.File(path, "a") as f:
        root = f["model_weights"]
        names = _layer_names(root)
        del root["batch_normalization_11"]
        del root["S3_c21"]
        root.attrs["layer_names"] = np.array(
            [n.encode() for n in names if n not in ("batch_normalization_11", "S3_c21")], dtype="S")
    model = build_model()
    before = _weights_of(model)
    with pytest.raises(WeightsError) as info:
        load_legacy_weights(model, path)
    message = str(info.value)
    assert "missing.hdf5" in message and "2 problem(s)" in message
    assert "after 'res2_c12' (our 'res2_BN6'), found 0" in message
    assert "missing layer 'S3_c21'" in message
    for key, value in _weights_of(model).items():
        np.testing.assert_array_equal(value, before[key])


def test_wrong_architecture_message_is_short(reference):
    from epi_orm_keras.weights import load_legacy_weights

    cfg = ModelConfig(filters=64)
    with pytest.raises(WeightsError) as info:
        load_legacy_weights(build_model(cfg), reference / FILE, cfg)
    message = str(info.value)
    count = int(re.search(r"(\d+) problem\(s\)", message).group(1))
    assert count > 80                                    # nearly every layer mismatches
    assert f"... and {count - 12} more" in message
    assert len(message.splitlines()) == 14 and len(message) < 3000


def test_empty_and_non_hdf5_files(tmp_path):
    empty = tmp_path / "empty.hdf5"
    empty.write_bytes(b"")
    with pytest.raises(WeightsError, match=r"empty\.hdf5: empty file \(0 bytes\)"):
        load_model_file(empty)
    text = tmp_path / "model.hdf5"
    text.write_text("<html>404 Not Found</html>")
    with pytest.raises(WeightsError, match=r"model\.hdf5: not an HDF5 file \(26 bytes, "
                                           r"starting b'<html>40'\)"):
        load_model_file(text)
    renamed = tmp_path / "x.weights.h5"
    shutil.copy(text, renamed)
    with pytest.raises(WeightsError, match=r"x\.weights\.h5: not an HDF5 file"):
        load_model_file(renamed)


@pytest.mark.slow
def test_override_order_and_saved_order(reference, tmp_path, small_keras_model):
    loaded = load_model_file(reference / FILE, input_y_order="top-first")
    cfg = loaded.model_config
    assert cfg.input_y_order == "top-first"
    with pytest.raises(ValueError, match=r"--input-y-order must be one of .*'sideways'"):
        load_model_file(reference / FILE, input_y_order="sideways")
    # This project's models: the order in the .keras file's config, top-first by default.
    model = load_model_file(small_keras_model)
    cfg = model.model_config
    assert cfg.input_y_order == "top-first" == model.get_config()["input_y_order"]
    bottom = load_model_file(small_keras_model, input_y_order="bottom-first")
    cfg = bottom.model_config
    assert cfg.input_y_order == "bottom-first" == bottom.model_config.input_y_order
    for a, b in zip(model.weights, bottom.weights):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    build_model(ModelConfig(filters=4, input_y_order="bottom-first")).save(tmp_path / "b.keras")
    loaded = load_model_file(tmp_path / "b.keras")
    cfg = loaded.model_config
    assert cfg.input_y_order == "bottom-first"


@pytest.fixture
def small_keras_model(tmp_path):
    path = tmp_path / "tiny.keras"
    build_model(ModelConfig(filters=4)).save(path)
    return path
