"""Teacher labels (teacher.py): a published map placed, masked and refused as
the contract says, its provenance in the cache and the fingerprint."""


import h5py
import imageio.v3 as iio
import numpy as np
import pytest

from epi_orm_keras import cache, formats, lightfield, sources, teacher
from epi_orm_keras.config import CacheSettings

SIZE, MAP = 40, 30              # views 40x40, the teacher's map 30x30 at offset 5

CFG = f"""[intrinsics]
image_resolution_x_px = {SIZE}
image_resolution_y_px = {SIZE}
[meta]
disp_min = -2.0
disp_max = 2.0
"""


def _root(tmp_path, names=("foo",)):
    """A data folder with no-GT scenes additional/<name> (17 random views, a cfg)."""
    rng = np.random.default_rng(1)
    root = tmp_path / "hci"
    for name in names:
        scene = root / "additional" / name
        scene.mkdir(parents=True)
        for row, col in dict.fromkeys(lightfield.cross_views()):
            iio.imwrite(scene / lightfield.view_file_name(row, col),
                        rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8))
        (scene / "parameters.cfg").write_text(CFG)
    return root


def _map(folder, name, values):
    folder.mkdir(parents=True, exist_ok=True)
    formats.write_pfm(folder / f"{name}.pfm", np.asarray(values, np.float32))
    return folder / f"{name}.pfm"


def _step_map():
    """0.5 px on the left half, -0.5 px on the right: one vertical edge."""
    values = np.full((MAP, MAP), 0.5, np.float32)
    values[:, MAP // 2:] = -0.5
    return values


def test_map_is_centred_and_unlabelled_outside(tmp_path):
    root = _root(tmp_path)
    values = np.random.default_rng(2).uniform(-1, 1, (MAP, MAP)).astype(np.float32)
    settings = CacheSettings(data_dir=str(root), label_maps=(str(_map(tmp_path / "m", "foo",
                                                                           values)),))
    (labels,) = teacher.teacher_maps(settings).values()
    assert labels.method == "m" and labels.scene == (root / "additional" / "foo").resolve()
    assert labels.provenance.startswith("teacher labels: m's published map foo.pfm (sha256 ")
    assert labels.provenance.endswith("not ground truth")
    label = teacher.teacher_label(labels)
    offset = (SIZE - MAP) // 2
    np.testing.assert_array_equal(label[offset:offset + MAP, offset:offset + MAP], values)
    outside = np.ones((SIZE, SIZE), bool)
    outside[offset:offset + MAP, offset:offset + MAP] = False
    assert np.isnan(label[outside]).all()


def test_reflective_mask_is_unlabelled(tmp_path):
    root = _root(tmp_path)
    mask = np.zeros((SIZE, SIZE, 4), np.uint8)
    mask[..., 0] = 255                      # the colour channels mean nothing: alpha marks
    mask[:8, :, 3] = 255
    (root / teacher.INVALID_AREA_DIR / "foo").mkdir(parents=True)
    iio.imwrite(root / teacher.INVALID_AREA_DIR / "foo" / teacher.INVALID_AREA_FILE, mask)
    settings = CacheSettings(data_dir=str(root),
                             label_maps=(str(_map(tmp_path / "m", "foo", _step_map())),))
    (labels,) = teacher.teacher_maps(settings).values()
    label = teacher.teacher_label(labels)
    offset = (SIZE - MAP) // 2
    assert np.isnan(label[:8]).all()                           # the mask's rows
    np.testing.assert_array_equal(label[8:offset + MAP, offset:offset + MAP],
                                  _step_map()[8 - offset:])
    assert np.isfinite(label).sum() == (offset + MAP - 8) * MAP


def test_bad_maps_are_refused_naming_the_file(tmp_path):
    root = _root(tmp_path)
    cases = [(np.ones((MAP + 1, MAP), np.float32), "is 30x31, the views are 40x40"),
             (np.full((MAP, MAP), np.nan, np.float32), "no finite disparity"),
             (np.full((MAP, MAP), 9.0, np.float32), "values 9 to 9 px, but parameters.cfg"),
             (np.ones((SIZE + 2, SIZE + 2), np.float32), "is 42x42, the views are 40x40")]
    for values, message in cases:
        path = _map(tmp_path / "bad", "foo", values)
        settings = CacheSettings(data_dir=str(root), label_maps=(str(path),))
        with pytest.raises(cache.CacheError, match=f"{path}: .*" if "values" not in message
                           else str(path)) as info:
            sources.training_scenes(settings)
        assert message in str(info.value), str(info.value)


def test_benchmark_and_gt_scenes_are_refused_as_labels(tmp_path, data_dir):
    root = _root(tmp_path)
    cotton = _map(tmp_path / "peer", "cotton", np.zeros((MAP, MAP)))
    with pytest.raises(cache.CacheError, match=r"cotton.pfm: 'cotton' is one of the paper's "
                                               r"reported scenes .*teacher-label source"):
        sources.training_scenes(CacheSettings(data_dir=str(root), label_maps=(str(cotton),)))
    # In a folder of maps a peer's benchmark map is passed over, never used.
    _map(tmp_path / "peer", "foo", np.zeros((MAP, MAP)))
    scenes = sources.training_scenes(CacheSettings(data_dir=str(root),
                                                   label_maps=(str(tmp_path / "peer"),)))
    assert [p.name for p in scenes] == ["foo"]
    only_peers = tmp_path / "only"
    _map(only_peers, "dino", np.zeros((MAP, MAP)))
    with pytest.raises(cache.CacheError, match="no map of a training scene without GT"):
        sources.training_scenes(CacheSettings(data_dir=str(root), label_maps=(str(only_peers),)))
    antinous = _map(tmp_path / "a", "antinous", np.zeros((490, 490)))
    with pytest.raises(cache.CacheError, match="has its own ground truth"):
        sources.training_scenes(CacheSettings(data_dir=str(data_dir),
                                              label_maps=(str(antinous),)))


def test_fingerprint_follows_the_map_and_the_cache_names_its_labels(tmp_path):
    root = _root(tmp_path)
    path = _map(tmp_path / "m", "foo", _step_map())
    settings = CacheSettings(data_dir=str(root), label_maps=(str(path),), refocus=0,
                             synthetic=0, val_scenes=(), texture_scenes=(),
                             holdout_scenes=("foo",), holdout_rows=SIZE // 2, patch_width=9)
    before = sources.fingerprint(settings)
    _map(tmp_path / "m", "foo", -_step_map())
    assert sources.fingerprint(settings) != before
    with pytest.warns(UserWarning, match=r"labelled: foo \(teacher labels\)"):
        built = cache.build_cache(tmp_path / "c.h5", settings, log=lambda *a: None)
    with h5py.File(built) as f:
        for group in (f["train/foo"], f["val/foo_holdout"]):
            assert group.attrs["kind"] == "partial"
            assert group.attrs["labels"].startswith("teacher labels: m's published map foo.pfm")
    loaded = cache.load_cache(built, "top-first")
    assert loaded.kinds() == {"foo": "partial"}
    label = loaded.train[0].levels[0].label
    assert np.isfinite(label).sum() == MAP * MAP and np.nanmax(label) == 0.5


def test_defaults_leave_old_fingerprints_alone():
    """Caches built before the teacher fields existed stay valid."""
    assert "label_maps" not in CacheSettings().to_json()
    assert "label_maps" in CacheSettings(label_maps=("x.pfm",)).to_json()


def test_epinet_maps_place_at_eleven_pixels(data_dir):
    maps = data_dir.parent / "method_maps" / "epinet"
    if not maps.is_dir():
        pytest.skip(f"EPINET's published maps not found at {maps}")
    settings = CacheSettings(data_dir=str(data_dir), label_maps=(str(maps),))
    found = teacher.teacher_maps(settings)
    assert sorted(p.name for p in found) == ["greek", "kitchen", "rosemary", "vinyl"]
    greek = next(t for p, t in found.items() if p.name == "greek")
    label = teacher.teacher_label(greek)
    raw = formats.read_pfm(maps / "greek.pfm")
    np.testing.assert_array_equal(label[11:501, 11:501], raw)
    assert np.isnan(label[:11]).all() and np.isnan(label[:, 501:]).all()
    kitchen = next(t for p, t in found.items() if p.name == "kitchen")
    assert kitchen.mask is not None
    alpha = iio.imread(kitchen.mask)[..., 3] > 0
    assert np.isnan(teacher.teacher_label(kitchen)[alpha]).all()
