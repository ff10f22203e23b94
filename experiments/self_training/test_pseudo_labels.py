"""Self-training: pseudo GT from a teacher's symmetric predictions
(pseudo_labels.py), and the core's cache and sampler with partial labels."""

import json
import shutil

import numpy as np
import pytest

from epi_orm_keras.config import PatchConfig
from epi_orm_keras import cache, formats, lightfield
from epi_orm_keras.cache import CacheSettings
from epi_orm_keras.config import ModelConfig
from epi_orm_keras.hci import GT_FILE
from experiments.self_training import config, pseudo_gt, pseudo_labels

SIZE = 64


@pytest.fixture(scope="module")
def labelled(data_dir, tmp_path_factory):
    """greek's cross views cropped to 64x64 (no GT), a random 4-filter teacher,
    and its pseudo labels at the median spread (about half the grid)."""
    import imageio.v3 as iio
    import keras

    from epi_orm_keras.model import build_model

    root = tmp_path_factory.mktemp("pseudo")
    crop = root / "captures" / "greekcrop"
    crop.mkdir(parents=True)
    for view in sorted((data_dir / "additional" / "greek").glob("input_Cam*.png")):
        iio.imwrite(crop / view.name, iio.imread(view)[200:200 + SIZE, 240:240 + SIZE])
    keras.utils.set_random_seed(3)
    build_model(ModelConfig(filters=4)).save(root / "teacher.keras")
    cfg = config.PseudoLabelConfig(out=str(root / "labels"), weights=str(root / "teacher.keras"),
                                          scenes=(), lf_dirs=(str(crop),), stride=2, threshold=10.0)
    pseudo_labels.label_scenes(cfg, log=lambda *a: None)
    spread = formats.read_pfm(root / "labels" / "greekcrop" / pseudo_gt.SPREAD_FILE)
    threshold = float(np.nanmedian(spread))
    lines = []
    cfg = config.PseudoLabelConfig(**{**cfg.__dict__, "threshold": threshold})
    record, = pseudo_labels.label_scenes(cfg, log=lines.append)
    assert any("teacher maps of an earlier run reused" in line for line in lines), lines
    return root, crop, threshold, record


def test_pseudo_gt_is_the_median_where_the_copies_agree(labelled):
    """The maps equal a numpy median/spread of the model's 8 symmetric
    predictions on the stride-2 grid; the pseudo GT keeps the median where the
    spread is within the threshold; the record names the teacher and coverage."""
    import keras

    from epi_orm_keras import epi, symmetry
    from epi_orm_keras.inference import _predict_padded

    root, crop, threshold, record = labelled
    scene = root / "labels" / "greekcrop"
    median = formats.read_pfm(scene / pseudo_gt.MEDIAN_FILE)
    spread = formats.read_pfm(scene / pseudo_gt.SPREAD_FILE)
    label = formats.read_pfm(scene / GT_FILE)
    model = keras.saving.load_model(root / "teacher.keras")
    lf = lightfield.read_light_field(crop)
    ys, xs = np.mgrid[1:SIZE:2, 1:SIZE:2]
    ys, xs = ys.ravel(), xs.ravel()
    px, py = epi.cut_patch_pairs(epi.stacks_from_light_field(lf, PatchConfig()), ys, xs)
    preds = np.stack([_predict_padded(model, *map(np.ascontiguousarray,
                                                  symmetry.apply_symmetry(px, py, s)), 256)
                      for s in symmetry.SYMMETRIES])
    np.testing.assert_allclose(median[ys, xs], np.median(preds, axis=0), atol=2e-5)
    np.testing.assert_allclose(spread[ys, xs], preds.max(0) - preds.min(0), atol=4e-5)
    off_grid = np.ones((SIZE, SIZE), bool)
    off_grid[ys, xs] = False
    assert np.isnan(median[off_grid]).all() and np.isnan(label[off_grid]).all()
    keep = spread[ys, xs] <= threshold
    np.testing.assert_array_equal(label[ys, xs][keep], median[ys, xs][keep])
    assert np.isnan(label[ys, xs][~keep]).all() and 0.3 < keep.mean() < 0.7
    assert record["coverage"] == pytest.approx(keep.mean())
    assert record["teacher_sha256"] == pseudo_gt.file_sha256(root / "teacher.keras")
    assert record["symmetries"][0] == [False, False, False] and len(record["symmetries"]) == 8
    assert json.loads((scene / pseudo_gt.RECORD_FILE).read_text()) == record


def test_epir_of_a_pseudo_gt_equals_it_as_gt_and_no_nan_reaches_the_loss(labelled, tmp_path):
    """The cache of the pseudo-label scene folder (--extra-scenes, kind
    "partial") equals the cache of a copy of the views with the pseudo GT as
    gt_disp_lowres.pfm (every refocus level's stacks and labels); batches hold
    only labelled centres; the compiled loss is the MAE over the batch's (all
    labelled) samples."""
    import keras

    from epi_orm_keras import sampling
    from epi_orm_keras.model import build_model
    from epi_orm_keras.optimizer import compile_model

    root, crop, _, _ = labelled
    common = dict(refocus=3, synthetic=0, synthetic_size=(SIZE, SIZE), texture_scenes=())
    scene = root / "labels" / "greekcrop"
    assert (scene / "input_Cam040.png").is_symlink()
    pseudo = cache.build_cache(tmp_path / "pseudo.h5", CacheSettings(
        data_dir=None, extra_scenes=(str(scene),), **common), log=lambda *a: None)
    as_gt = tmp_path / "hci" / "additional" / "greekcrop"
    shutil.copytree(crop, as_gt)
    shutil.copy(scene / GT_FILE, as_gt / GT_FILE)
    with pytest.warns(UserWarning, match="training scenes without GT"):
        plain = cache.build_cache(tmp_path / "gt.h5", CacheSettings(
            data_dir=str(tmp_path / "hci"), **common), log=lambda *a: None)
    (scene,) = cache.load_cache(pseudo, "top-first").train
    (reference,) = cache.load_cache(plain, "top-first").train
    assert scene.kind == "partial" and reference.kind == "partial"
    levels = scene.levels
    assert len(levels) == 3 and len({s.alpha for s in levels}) == 3
    for a, b in zip(levels, reference.levels):
        assert a.alpha == b.alpha
        np.testing.assert_array_equal(a.stacks.rows, b.stacks.rows)
        np.testing.assert_array_equal(a.stacks.cols, b.stacks.cols)
        np.testing.assert_array_equal(a.label, b.label)          # NaN where NaN
    np.testing.assert_array_equal(scene.centres, reference.centres)

    label = levels[0].label
    assert np.isnan(label).mean() > 0.5
    data = sampling.PatchDataset([scene], 64, 30, seed=4)
    for step in range(30):
        rng = sampling.batch_generator(sampling.TRAIN_STREAM, 4, step)
        _, level_ids, ys, xs = sampling.draw_indices([scene], rng, 64)
        assert np.isfinite(label[ys, xs]).all()
        _, labels = data[step]
        assert np.isfinite(labels).all()
    keras.utils.set_random_seed(0)
    model = build_model(ModelConfig(filters=4))
    compile_model(model, 1e-4)
    inputs, labels = data[0]
    pred = np.asarray(model.predict_on_batch(inputs)).reshape(-1)
    loss = float(model.test_on_batch(inputs, labels))
    assert loss == pytest.approx(float(np.mean(np.abs(pred - labels.reshape(-1)))), rel=1e-5)


def test_held_out_scenes_are_refused_as_sources(labelled, data_dir, tmp_path):
    root, crop, _, _ = labelled
    for kwargs, match in [
        ({"scenes": ("cotton",), "data_dir": str(data_dir)},
         "'cotton' is one of the paper's reported scenes"),
        ({"scenes": ("bedroom",), "data_dir": str(data_dir)}, "benchmark folder test/"),
    ]:
        cfg = config.PseudoLabelConfig(out=str(tmp_path / "x"),
                                              weights=str(root / "teacher.keras"), **kwargs)
        with pytest.raises(pseudo_gt.PseudoLabelError, match=match):
            pseudo_labels.label_scenes(cfg, log=lambda *a: None)
    renamed = tmp_path / "stratified" / "mine"
    shutil.copytree(crop, renamed)
    cfg = config.PseudoLabelConfig(out=str(tmp_path / "x"), scenes=(),
                                          weights=str(root / "teacher.keras"),
                                          lf_dirs=(str(renamed),))
    with pytest.raises(pseudo_gt.PseudoLabelError, match=r"mine.*benchmark folder stratified/"):
        pseudo_labels.label_scenes(cfg, log=lambda *a: None)
    assert not (tmp_path / "x").exists()
    # A scene folder named like a test scene is refused by the cache too.
    forged = tmp_path / "forged" / "cotton"
    shutil.copytree(root / "labels" / "greekcrop", forged, symlinks=True)
    with pytest.raises(cache.CacheError, match="'cotton' is one of the paper's reported scenes "
                                               ".*cannot be a training scene"):
        cache.training_scenes(CacheSettings(data_dir=None, extra_scenes=(str(forged),)))


@pytest.mark.slow
def test_every_source_is_checked_before_the_first_is_labelled(labelled, tmp_path, capsys):
    """--lf-dirs alone labels only those folders (no default scenes added); an
    empty folder after a good one is refused before anything is labelled; a
    threshold no pixel meets is refused for that scene, without a GT file."""
    root, crop, _, _ = labelled
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "out"
    code = pseudo_labels.main(["--out", str(out), "--weights", str(root / "teacher.keras"),
                               "--lf-dirs", str(crop), str(empty), "--stride", "8"])
    err = capsys.readouterr().err
    assert code == 2 and str(empty) in err and "Traceback" not in err
    assert not out.exists()
    cfg = config.PseudoLabelConfig(out=str(out), weights=str(root / "teacher.keras"),
                                          scenes=(), lf_dirs=(str(crop),), stride=8,
                                          threshold=1e-12)
    with pytest.raises(pseudo_gt.PseudoLabelError, match="no pixel of greekcrop"):
        pseudo_labels.label_scenes(cfg, log=lambda *a: None)
    assert not (out / "greekcrop" / GT_FILE).exists()
    # --lf-dirs alone: the default scenes are not added.
    assert pseudo_labels.main(["--out", str(out), "--weights", str(root / "teacher.keras"),
                               "--lf-dirs", str(crop), "--stride", "8", "--threshold", "10"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["greekcrop"]
