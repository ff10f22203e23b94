import dataclasses
import shutil

import h5py
import numpy as np
import pytest

from epi_orm_keras import cache, refocus, sampling, sources, synthetic

@pytest.fixture(scope="module")
def settings(tiny_data):
    """The tiny training data refocused at 2 levels (EPIR), with overrides."""
    return lambda **kw: tiny_data(**{"refocus": 2, **kw})


@pytest.fixture(scope="module")
def small_cache(tmp_path_factory, settings):
    path = tmp_path_factory.mktemp("cache") / "c.h5"
    cache.build_cache(path, settings(), log=lambda *a: None)
    return path


def test_fingerprint_changes_with_settings(settings):
    base = sources.fingerprint(settings())
    assert sources.fingerprint(settings()) == base
    for change in (dict(refocus=3), dict(synthetic=2), dict(synthetic_seed=5),
                   dict(patch_width=31), dict(texture_scenes=("greek",))):
        assert sources.fingerprint(settings(**change)) != base, change


def test_fingerprint_hashes_every_input_file(data_dir, tmp_path, settings):
    """One changed byte in any input file of a scene (a view PNG, the GT, the
    cfg) changes the fingerprint; restoring it restores the fingerprint."""
    root = tmp_path / "hci"
    shutil.copytree(data_dir / "additional" / "antinous", root / "additional" / "antinous")
    scene = settings(data_dir=str(root), synthetic=0)
    original = sources.fingerprint(scene)
    for name in ("input_Cam040.png", "input_Cam076.png", "gt_disp_lowres.pfm",
                 "parameters.cfg"):
        path = root / "additional" / "antinous" / name
        data = bytearray(path.read_bytes())
        middle = len(data) // 2
        data[middle] ^= 0x01
        path.write_bytes(bytes(data))
        assert sources.fingerprint(scene) != original, name
        data[middle] ^= 0x01
        path.write_bytes(bytes(data))
        assert sources.fingerprint(scene) == original, name


def test_cache_contents_and_stale_detection(small_cache, settings):
    loaded = cache.load_cache(small_cache, sources.fingerprint(settings()))
    train = loaded.train
    val = loaded.val
    attrs = loaded.attrs
    assert [len(levels) for levels in train] == [2] and len(val) == 1
    lf = synthetic.generate_light_field(1000, synthetic.SyntheticConfig(height=64, width=64))
    alphas = refocus.refocus_schedule(*lf.disparity_range(), 2)
    np.testing.assert_allclose([s.alpha for s in train[0]], alphas)
    np.testing.assert_allclose(train[0][1].label, lf.gt_disp - np.float32(alphas[1]), atol=1e-6)
    with pytest.raises(cache.CacheError, match=r"c\.h5: stale cache"):
        cache.load_cache(small_cache, sources.fingerprint(settings(refocus=3)))


def test_truncated_and_foreign_cache(small_cache, tmp_path, settings):
    truncated = tmp_path / "trunc.h5"
    truncated.write_bytes(small_cache.read_bytes()[:5000])
    with pytest.raises(cache.CacheError, match=r"trunc\.h5: truncated or corrupt"):
        cache.load_cache(truncated)
    with pytest.raises(cache.CacheError, match=r"trunc\.h5: truncated or corrupt"):
        cache.ensure_cache(truncated, settings())
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = 1
    with pytest.raises(cache.CacheError, match=r"foreign\.h5: not an EPI-ORM patch cache"):
        cache.load_cache(foreign)


def test_sampled_patches_equal_refocused_slices(small_cache):
    loaded = cache.load_cache(small_cache)
    train = loaded.train
    lf = synthetic.generate_light_field(1000, synthetic.SyntheticConfig(height=64, width=64))
    alphas = [s.alpha for s in train[0]]
    px, py, labels = sampling.sample_batch(train, np.random.default_rng(5), 32)
    _, level_ids, ys, xs = sampling.draw_indices(train, np.random.default_rng(5), 32)
    assert ys.min() >= 14 and ys.max() < 50 and xs.min() >= 14 and xs.max() < 50
    assert set(level_ids.tolist()) == {0, 1}
    for i in range(32):
        shifted = refocus.refocus_light_field(lf, alphas[level_ids[i]])
        rows = np.clip(np.rint(shifted.row_stack()), 0, 255).astype(np.uint8)
        cols = np.clip(np.rint(shifted.col_stack()), 0, 255).astype(np.uint8)
        y, x = ys[i], xs[i]
        scale = np.float32(1 / 255)      # the original's np.float32((1/255) * patch)
        np.testing.assert_array_equal(px[i], rows[:, y, x - 14:x + 15].astype(np.float32) * scale)
        np.testing.assert_array_equal(py[i], cols[:, y - 14:y + 15, x].astype(np.float32) * scale)
        assert labels[i, 0, 0, 0] == pytest.approx(lf.gt_disp[y, x] - alphas[level_ids[i]], abs=1e-6)


def test_patch_dataset_is_a_function_of_seed_and_step(small_cache):
    """Item i of a dataset starting at step k is batch k + i of the stream, in
    any order of access; another seed or stream gives other batches."""
    loaded = cache.load_cache(small_cache)
    train = loaded.train
    whole = sampling.PatchDataset(train, batch_size=8, steps=6, seed=3)
    tail = sampling.PatchDataset(train, batch_size=8, steps=2, seed=3, first_step=4)
    later = [tail[1], tail[0]]
    for i, batch in ((5, later[0]), (4, later[1])):
        (inputs, labels), (inputs2, labels2) = whole[i], batch
        np.testing.assert_array_equal(inputs["input_x"], inputs2["input_x"])
        np.testing.assert_array_equal(inputs["input_y"], inputs2["input_y"])
        np.testing.assert_array_equal(labels, labels2)
    px, py, labels = sampling.sample_batch(train, np.random.default_rng([0, 3, 5]), 8)
    np.testing.assert_array_equal(whole[5][0]["input_x"], px)
    other_seed = sampling.PatchDataset(train, batch_size=8, steps=6, seed=4)
    other_stream = sampling.PatchDataset(train, 8, 6, seed=3, stream=sampling.BN_STREAM)
    assert not np.array_equal(other_seed[5][1], whole[5][1])
    assert not np.array_equal(other_stream[5][1], whole[5][1])
    assert len(whole) == 6
    with pytest.raises(IndexError, match="index 6 outside"):
        whole[6]


def test_no_training_data_is_an_error(tmp_path, settings):
    with pytest.raises(cache.CacheError, match="no training data"):
        cache.build_cache(tmp_path / "x.h5", settings(synthetic=0))


def test_validation_on_test_scene_refused(tmp_path, data_dir, settings):
    with pytest.raises(cache.CacheError, match="'cotton' is one of the paper's reported scenes .*"
                                               "it cannot be a validation scene"), \
            pytest.warns(UserWarning, match="training scenes without GT or not found"):
        cache.build_cache(tmp_path / "x.h5", settings(data_dir=str(data_dir), synthetic=0,
                                                       refocus=0, val_scenes=("cotton",)),
                          log=lambda *a: None)


def test_holdout_region_never_shares_a_pixel_with_training(data_dir, tmp_path, settings):
    """antinous held out: training patches come from its top rows only, the
    `antinous_holdout` validation pixels from its bottom rows, and no patch of
    one reads a row of the other; validation is scored per scene."""
    import keras

    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.model import build_model
    from epi_orm_keras.validation import monitor_choices, validation_logs, validation_pixels

    held = settings(data_dir=str(data_dir), synthetic=0, val_scenes=("synthetic",),
                    holdout_scenes=("antinous",), holdout_rows=128)
    path = tmp_path / "h.h5"
    with pytest.warns(UserWarning, match="training scenes without GT or not found"):
        cache.build_cache(path, held, log=lambda *a: None)
    loaded = cache.load_cache(path)
    train = loaded.train
    val = loaded.val
    assert [levels[0].name for levels in train] == ["antinous"]
    assert [source.name for source in val] == ["antinous_holdout", "synthetic_val"]
    assert train[0][0].centre_rows == (14, 370) and len(train[0]) == 2
    assert val[0].centre_rows == (398, 498)
    _, _, ys, _ = sampling.draw_indices(train, np.random.default_rng(0), 20000)
    picks = validation_pixels(val, 0, 15, 0)
    val_ys = picks[0][1]
    assert ys.min() >= 14 and ys.max() == 369 and val_ys.min() == 398 and val_ys.max() == 496
    assert ys.max() + 14 < val_ys.min() - 14          # patch rows 0..383 vs 384..510
    assert picks[0][1].size == (497 - 398) * 482
    keras.utils.set_random_seed(0)
    logs = validation_logs(build_model(ModelConfig(filters=4)), validation_pixels(val, 300, 15, 0))
    assert {"val_badpix_0.07", "val_antinous_holdout_badpix_0.07",
            "val_synthetic_val_mse_x100"} <= set(logs)
    assert monitor_choices([s.name for s, _, _ in picks]) == [
        "val_badpix_0.07", "val_antinous_holdout_badpix_0.07", "val_synthetic_val_badpix_0.07"]
    with pytest.raises(cache.CacheError, match=r"holdout scenes \['greek'\] are not training"):
        cache.build_cache(tmp_path / "g.h5", dataclasses.replace(held, holdout_scenes=(
            "greek",)), log=lambda *a: None)


