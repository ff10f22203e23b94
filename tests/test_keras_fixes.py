"""keras_fixes: the workarounds change no file Keras writes."""

import zipfile

import h5py
import numpy as np
import pytest


def _contents(path):
    """A .keras file's config and every weight array, by name."""
    with zipfile.ZipFile(path) as archive:
        config = archive.read("config.json")
        with archive.open("model.weights.h5") as handle, h5py.File(handle) as weights:
            arrays = {}
            weights.visititems(lambda name, item: arrays.__setitem__(name, item[()])
                               if isinstance(item, h5py.Dataset) else None)
    return config, arrays


@pytest.mark.slow
def test_cached_skip_sets_are_keras_own_and_save_the_same_file(tmp_path, monkeypatch):
    import keras
    from keras.src.backend.common import global_state
    from keras.src.layers.layer import Layer
    from keras.src.saving import saving_lib

    from epi_orm_keras import keras_fixes
    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.model import build_model
    from epi_orm_keras.optimizer import compile_model

    # Importing Keras through the package filled the cache, with Keras' own sets.
    keys = {t: keras_fixes.SKIPSET_KEY.format(t) for t in keras_fixes.SKIPSET_TYPES}
    cached = global_state.get_global_attribute(keys["Layer"])
    # Dunder names are skipped before the set is read (and a class may gain
    # ``__annotations__`` once something asks for them): compare the rest.
    named = {"_self_unconditional_dependency_names", *dir(Layer())}
    assert {n for n in cached if not n.startswith("__")} == \
        {n for n in named if not n.startswith("__")}
    assert keras_fixes.cache_saving_skipsets() == []            # once only

    model = build_model(ModelConfig(filters=2))
    compile_model(model, 1e-3)
    model.optimizer.build(model.trainable_variables)            # its state saved too
    built = []
    original = saving_lib.get_attr_skipset

    def counting(obj_type):
        if global_state.get_global_attribute(keys.get(obj_type, "")) is None:
            built.append(obj_type)
        return original(obj_type)

    monkeypatch.setattr(saving_lib, "get_attr_skipset", counting)
    model.save(tmp_path / "cached.keras")
    assert built == []                                          # no set rebuilt
    for key in keys.values():
        monkeypatch.setattr(global_state.GLOBAL_STATE_TRACKER, key, None)
    model.save(tmp_path / "keras.keras")
    assert len(built) > 100                                     # Keras' path: one per layer
    (config_a, arrays_a), (config_b, arrays_b) = (_contents(tmp_path / name)
                                                  for name in ("cached.keras", "keras.keras"))
    assert config_a == config_b and sorted(arrays_a) == sorted(arrays_b)
    assert len(arrays_a) > 200                                  # the optimizer's state too
    for name, array in arrays_a.items():
        np.testing.assert_array_equal(array, arrays_b[name], err_msg=name)
    loaded = keras.saving.load_model(tmp_path / "cached.keras")
    for a, b in zip(loaded.weights, model.weights, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
