"""Where a cache's data come from (sources.py): the fingerprint, the
guards on held-out scenes and names, source kinds, the held-out region."""

import dataclasses
import shutil

import numpy as np
import pytest

from epi_orm_keras import cache, formats, sampling, sources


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
                    holdout_scenes=("antinous",), holdout_rows=128, patch_width=29)
    path = tmp_path / "h.h5"
    with pytest.warns(UserWarning, match="training scenes without GT or not found"):
        cache.build_cache(path, held, log=lambda *a: None)
    loaded = cache.load_cache(path, "top-first")
    train = loaded.train
    val = loaded.val
    assert [scene.name for scene in train] == ["antinous"]
    assert [source.name for source in val] == ["antinous_holdout", "synthetic_val"]
    assert train[0].centre_rows == (14, 370) and len(train[0].levels) == 2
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


def test_scene_name_collisions_are_refused_naming_both_folders(tmp_path, data_dir):
    from epi_orm_keras.cache import CacheSettings

    renders = tmp_path / "renders"
    shutil.copytree(data_dir / "additional" / "antinous", renders / "antinous")
    settings = CacheSettings(data_dir=str(data_dir), extra_scenes=(str(renders / "antinous"),))
    with pytest.raises(cache.CacheError, match=r"'antinous' is taken twice: .*additional/antinous "
                                               r"and .*renders/antinous"):
        cache.training_scenes(settings)
    other = tmp_path / "elsewhere" / "antinous"
    shutil.copytree(renders / "antinous", other)
    settings = CacheSettings(data_dir=None, extra_scenes=(str(renders / "antinous"), str(other)))
    with pytest.raises(cache.CacheError, match="taken twice"):
        cache.training_scenes(settings)


def test_a_gt_of_the_wrong_size_is_refused_before_the_build(data_dir, tmp_path, tiny_data):
    scene = tmp_path / "extra" / "mine"
    shutil.copytree(data_dir / "additional" / "greek", scene)
    formats.write_pfm(scene / "gt_disp_lowres.pfm", np.zeros((10, 12), np.float32))
    with pytest.raises(cache.CacheError, match=r"mine/gt_disp_lowres.pfm: disparity map is 12x10"):
        sources.training_scenes(tiny_data(extra_scenes=(str(scene),)))


def test_source_kinds_come_from_the_files(data_dir, tmp_path, tiny_data):
    """An extra scene's kind: a GT finite everywhere "gt", with NaN "partial",
    no GT file "none"; a GT with no finite value is refused before any build."""
    base = tmp_path / "scenes"
    kinds = {}
    for name, gt in (("full", np.zeros((512, 512), np.float32)),
                     ("part", np.where(np.eye(512, dtype=bool), 0.5, np.nan).astype(np.float32)),
                     ("none", None)):
        scene = base / name
        shutil.copytree(data_dir / "additional" / "greek", scene)
        if gt is not None:
            formats.write_pfm(scene / "gt_disp_lowres.pfm", gt)
        kinds[name] = sources.source_kind(scene)
    assert kinds == {"full": "gt", "part": "partial", "none": "none"}
    formats.write_pfm(base / "part" / "gt_disp_lowres.pfm", np.full((512, 512), np.nan, np.float32))
    with pytest.raises(cache.CacheError, match=r"part/gt_disp_lowres.pfm: no finite disparity"):
        sources.training_scenes(tiny_data(extra_scenes=(str(base / "part"),)))


def test_held_out_rule_sees_every_spelling(data_dir, tmp_path):
    """A benchmark scene reached by a category prefix, `..` or a symlink is
    refused as a texture, validation or training source."""
    from epi_orm_keras.config import CacheSettings

    for spelled in ("training/cotton", "additional/../training/cotton", "./training/dino"):
        with pytest.raises(sources.CacheError, match=r"'(cotton|dino)'.*cannot be a texture"):
            sources.texture_images(CacheSettings(data_dir=str(data_dir),
                                                 texture_scenes=(spelled,)))
    link = tmp_path / "my_scene"
    link.symlink_to(data_dir / "training" / "cotton", target_is_directory=True)
    with pytest.raises(sources.CacheError, match=r"my_scene: 'cotton' \(.*training/cotton\) is "
                                                 r"one of the paper's reported scenes"):
        sources.training_scenes(CacheSettings(data_dir=None, extra_scenes=(str(link),)))
    with pytest.raises(sources.CacheError, match="cannot be a validation scene"):
        sources.validation_scenes(CacheSettings(data_dir=str(data_dir),
                                                val_scenes=("stratified/../training/dino",)))


def test_fingerprint_follows_a_capture_layout_scenes_centre_view(tmp_path):
    """An --extra-scenes folder of <id>_RR_CC.png views: changing its centre
    view changes the fingerprint (so the cache is rebuilt)."""
    import imageio.v3 as iio

    from epi_orm_keras import formats, lightfield
    from epi_orm_keras.config import CacheSettings

    scene = tmp_path / "capture"
    scene.mkdir()
    rng = np.random.default_rng(0)
    for r, c in dict.fromkeys(lightfield.cross_views()):
        iio.imwrite(scene / f"0007_{r + 1:02d}_{c + 1:02d}.png",
                    rng.integers(0, 256, (40, 40, 3), dtype=np.uint8))
    formats.write_pfm(scene / "gt_disp_lowres.pfm", np.zeros((40, 40), np.float32))
    settings = CacheSettings(extra_scenes=(str(scene),), synthetic=0, val_scenes=(),
                             texture_scenes=())
    before = sources.fingerprint(settings)
    iio.imwrite(scene / "0007_05_05.png", rng.integers(0, 256, (40, 40, 3), dtype=np.uint8))
    assert sources.fingerprint(settings) != before
