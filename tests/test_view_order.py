"""The input_y view order carried from the model's config through the cache,
the sampler, training and the saved files (config.INPUT_Y_ORDERS)."""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from epi_orm_keras.cache import CacheSettings
from epi_orm_keras.config import ModelConfig

# Written by the authors' own define_epi (Keras 2 under tf_keras, three-output
# form, seeded weights); this repository does not carry that code. The file's
# README (beside it) says how it was made.
KERAS2_FILE = "keras2_reference/original_define_epi_3out.hdf5"


class _Recorder:
    """Wraps training.PatchDataset so that a test sees the batches fit() gets."""

    batches = []

    @classmethod
    def install(cls, monkeypatch):
        from epi_orm_keras import sampling, training

        cls.batches = []

        class Recording(sampling.PatchDataset):
            def __getitem__(self, index):
                item = super().__getitem__(index)
                cls.batches.append((self.first_step + index, item))
                return item

        monkeypatch.setattr(training, "PatchDataset", Recording)


def _authors_test_layout(lf, ys, xs):
    """input_y as the authors' test script cuts it: a (29, 9) slice of the
    centre-column views, then np.rot90(patch, 1, (0, 1)) (bottom view first)."""
    cols = lf.col_stack()                                   # (9, H, W, 3), top view first
    out = [np.rot90(cols[:, y - 14:y + 15, x].transpose(1, 0, 2), 1, (0, 1))
           for y, x in zip(ys, xs)]
    return np.stack(out).astype(np.float32) * np.float32(1 / 255)


@pytest.mark.slow
def test_init_weights_from_a_keras2_file_trains_and_saves_bottom_first(data_dir, tmp_path,
                                                                       monkeypatch):
    """Fine-tuning the authors' Keras-2 file: the run adopts its bottom-first
    order, the first batch's input_y equals the authors' test-layout patches
    of the same pixels, and the saved files and config.json say bottom-first."""
    import keras

    from epi_orm_keras import lightfield, sampling
    from epi_orm_keras.training import TrainConfig, train

    keras2 = data_dir.parent / KERAS2_FILE
    if not keras2.is_file():
        pytest.skip(f"needs the Keras-2 reference file {keras2}")
    root = tmp_path / "hci"
    shutil.copytree(data_dir / "additional" / "antinous", root / "additional" / "antinous")
    cfg = TrainConfig(run_dir=str(tmp_path / "run"), total_steps=1, steps_per_epoch=1,
                      batch_size=4, val_pixels=16, bn_batches=0, init_weights=str(keras2),
                      data=CacheSettings(data_dir=str(root), refocus=0, synthetic=0,
                                         synthetic_size=(64, 64), texture_scenes=()))
    _Recorder.install(monkeypatch)
    lines = []
    with pytest.warns(UserWarning, match="training scenes without GT"):
        train(cfg, log=lines.append, verbose=0)
    assert any("input_y bottom-first, the file's order" in line for line in lines), lines

    step, (inputs, labels) = _Recorder.batches[0]
    assert step == 0
    rng = sampling.batch_generator(sampling.TRAIN_STREAM, cfg.seed, 0)
    _, _, ys, xs = sampling.draw_indices(_one_scene(tmp_path), rng, 4)
    antinous = lightfield.read_light_field(root / "additional" / "antinous")
    np.testing.assert_array_equal(inputs["input_y"], _authors_test_layout(antinous, ys, xs))
    np.testing.assert_array_equal(labels.reshape(-1), antinous.gt_disp[ys, xs])

    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["model"]["input_y_order"] == "bottom-first"
    assert "input_y_order" not in json.dumps(saved["data"])   # the order is the model's alone
    for name in ("last.keras", "ckpt-000000001/model.keras"):
        model = keras.saving.load_model(tmp_path / "run" / name)
        assert model.model_config.input_y_order == "bottom-first", name


def _one_scene(tmp_path):
    from epi_orm_keras import cache

    return cache.load_cache(tmp_path / "run" / "cache.h5", "top-first").train


def test_a_conflicting_order_with_init_weights_is_refused(tmp_path):
    from epi_orm_keras.model import build_model
    from epi_orm_keras.training import TrainConfig, TrainConfigError, train

    build_model(ModelConfig(filters=4)).save(tmp_path / "top.keras")
    cfg = TrainConfig(run_dir=str(tmp_path / "run"), init_weights=str(tmp_path / "top.keras"),
                      model=ModelConfig(filters=4, input_y_order="bottom-first"))
    with pytest.raises(TrainConfigError, match=r"top.keras expects input_y top-first, but the "
                                               r"run asks for bottom-first"):
        train(cfg, log=lambda *a: None)
    assert not (tmp_path / "run" / "config.json").exists()
    shallow = dataclasses.replace(cfg, model=ModelConfig(filters=8, patch_width=19, res_blocks=1),
                                  data=dataclasses.replace(cfg.data, patch_width=19))
    with pytest.raises(TrainConfigError, match=r"top.keras is another network: patch_width 29 "
                                               r"\(the run: 19\), filters 4 \(the run: 8\), "
                                               r"res_blocks 6 \(the run: 1\); train with the "
                                               r"file's architecture"):
        train(shallow, log=lambda *a: None)
    assert not (tmp_path / "run" / "cache.h5").exists()          # refused before the cache


@pytest.mark.slow
def test_a_bottom_first_model_trains_and_validates_on_bottom_first_patches(tmp_path,
                                                                           monkeypatch,
                                                                           tiny_model):
    """From scratch with a bottom-first ModelConfig: every batch's input_y is
    the top-first cut reversed along the views, and the validation figures of
    the log are those of the saved model predicting bottom-first patches."""
    import keras

    from epi_orm_keras import cache, epi, hci, metrics, sampling
    from epi_orm_keras.run_folder import read_log
    from epi_orm_keras.training import TrainConfig, train
    from epi_orm_keras.validation import validation_pixels

    cfg = TrainConfig(run_dir=str(tmp_path / "run"), total_steps=3, steps_per_epoch=3,
                      batch_size=8, lr=1e-3, val_pixels=40, bn_batches=0,
                      model=tiny_model(input_y_order="bottom-first"),
                      data=CacheSettings(data_dir=None, refocus=2, synthetic=1,
                                         synthetic_size=(64, 64), texture_scenes=(),
                                         patch_width=tiny_model().patch_width))
    _Recorder.install(monkeypatch)
    train(cfg, log=lambda *a: None, verbose=0)
    loaded = cache.load_cache(tmp_path / "run" / "cache.h5", "bottom-first")
    train_sources = loaded.train
    val_sources = loaded.val
    assert {level.stacks.input_y_order for scene in train_sources + val_sources
            for level in scene.levels} \
        == {"bottom-first"}
    for step, (inputs, _) in _Recorder.batches:
        rng = sampling.batch_generator(sampling.TRAIN_STREAM, cfg.seed, step)
        scene_ids, level_ids, ys, xs = sampling.draw_indices(train_sources, rng, cfg.batch_size)
        for i in range(cfg.batch_size):
            stacks = train_sources[scene_ids[i]].levels[level_ids[i]].stacks
            top = epi.EPIStacks(stacks.rows, stacks.cols, stacks.margin, "top-first")
            _, py = epi.cut_patch_pairs(top, ys[i:i + 1], xs[i:i + 1])
            np.testing.assert_array_equal(inputs["input_y"][i], py[0, ::-1])

    model = keras.saving.load_model(tmp_path / "run" / "last.keras")
    assert model.model_config.input_y_order == "bottom-first"
    (scene, ys, xs), = validation_pixels(val_sources, cfg.val_pixels, hci.EVAL_BORDER, cfg.seed)
    (source,) = scene.levels
    top = epi.EPIStacks(source.stacks.rows, source.stacks.cols, source.stacks.margin, "top-first")
    px, py = epi.cut_patch_pairs(top, ys, xs)
    pred = np.asarray(model.predict_on_batch([px, np.ascontiguousarray(py[:, ::-1])])).reshape(-1)
    want = metrics.summarise_errors(pred - source.label[ys, xs])
    row = read_log(Path(cfg.run_dir) / "log.csv")[-1]
    assert float(row["val_mae"]) == pytest.approx(want["mae"], rel=1e-5)
    assert float(row["val_badpix_0.07"]) == pytest.approx(want["badpix_0.07"], abs=1e-9)
