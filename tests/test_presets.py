"""Presets are verified and found one way: the recorded checksum is checked
on every load, and a bundled name means the bundled preset."""

import json
import shutil

import h5py
import pytest

from epi_orm_keras import presets


def _tampered_copy(tmp_path):
    folder = tmp_path / "copy"
    shutil.copytree(presets.PRESET_DIR / presets.BUNDLED_PRESET, folder)
    with h5py.File(folder / presets.WEIGHTS_FILE, "r+") as f:
        kernels = []
        f.visititems(lambda name, obj: kernels.append(obj) if isinstance(obj, h5py.Dataset)
                     and obj.ndim == 4 else None)
        kernel = kernels[0]
        values = kernel[...]
        values.reshape(-1)[:16] *= 2.0**60            # exponents flipped
        kernel[...] = values
    return folder


def test_tampered_weights_are_refused_in_one_line(tmp_path):
    import epi_orm_keras
    from epi_orm_keras.weights import WeightsError

    folder = _tampered_copy(tmp_path)
    with pytest.raises(WeightsError, match=r"model.weights.h5: its SHA-256 .* is not the "
                                           r"7c1f46778d4e\.\.\. that metadata.json records"):
        epi_orm_keras.load(folder)
    with pytest.raises(presets.PresetError, match="weights were changed or damaged"):
        presets.load_preset(folder)


def test_saved_presets_record_their_checksum(small_weights, tmp_path):
    import epi_orm_keras

    preset = epi_orm_keras.load(small_weights).save_to_preset(tmp_path / "p")
    recorded = json.loads((preset / presets.METADATA_FILE).read_text())["weights_sha256"]
    import hashlib

    assert recorded == hashlib.sha256((preset / presets.WEIGHTS_FILE).read_bytes()).hexdigest()
    presets.verify_weights(preset)
    (preset / presets.WEIGHTS_FILE).write_bytes(b"\0" + (preset / presets.WEIGHTS_FILE)
                                                .read_bytes()[1:])
    with pytest.raises(presets.PresetError, match="changed or damaged"):
        presets.verify_weights(preset)


def test_a_bundled_name_means_the_bundled_preset(tmp_path, monkeypatch):
    impostor = tmp_path / presets.BUNDLED_PRESET
    shutil.copytree(_tampered_copy(tmp_path), impostor)
    monkeypatch.chdir(tmp_path)
    assert presets.preset_folder(presets.BUNDLED_PRESET) == (presets.PRESET_DIR
                                                             / presets.BUNDLED_PRESET)
    assert presets.describe(presets.BUNDLED_PRESET) == f"bundled preset {presets.BUNDLED_PRESET}"
    explicit = f"./{presets.BUNDLED_PRESET}"
    assert presets.preset_folder(explicit).resolve() == impostor.resolve()
    assert presets.describe(explicit) == f"preset folder {impostor.resolve()}"
    with pytest.raises(presets.PresetError, match="changed or damaged"):
        presets.load_preset(presets.preset_folder(explicit))
    assert presets.is_explicit_path("/abs/x") and presets.is_explicit_path("~/x")
    assert not presets.is_explicit_path("epi_orm_hci")
