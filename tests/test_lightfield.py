import shutil

import imageio.v3 as iio
import numpy as np
import pytest

from epi_orm_keras import data_folder, formats, hci, lightfield


# ------------------------------------------------------------------------ PFM

@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("shape", [(7, 5), (4, 6, 3)])
def test_pfm_round_trip_bit_exact(tmp_path, rng, little_endian, shape):
    data = rng.standard_normal(shape).astype(np.float32)
    data.flat[0] = np.inf
    data.flat[1] = np.nan
    path = tmp_path / "x.pfm"
    formats.write_pfm(path, data, little_endian=little_endian)
    back = formats.read_pfm(path)
    assert back.dtype == np.float32 and back.shape == shape
    assert back.tobytes() == data.tobytes()


def test_pfm_rows_stored_bottom_up_and_header(tmp_path):
    data = np.array([[1, 2, 3], [4, 5, 6]], dtype=np.float32)
    path = tmp_path / "x.pfm"
    formats.write_pfm(path, data)
    raw = path.read_bytes()
    assert raw.startswith(b"Pf\n3 2\n-1\n")
    body = np.frombuffer(raw[len(b"Pf\n3 2\n-1\n"):], dtype="<f4").reshape(2, 3)
    np.testing.assert_array_equal(body, [[4, 5, 6], [1, 2, 3]])


def test_pfm_big_endian_written_by_hand(tmp_path):
    values = np.array([[1.5, -2.0], [3.25, 4.0]], dtype=np.float32)
    path = tmp_path / "big.pfm"
    path.write_bytes(b"Pf\n2 2\n1.0\n" + values[::-1].astype(">f4").tobytes())
    np.testing.assert_array_equal(formats.read_pfm(path), values)


def test_real_gt_round_trip(cotton, tmp_path):
    gt = cotton.gt_disp
    assert gt.shape == (512, 512) and gt.dtype == np.float32
    assert -1.7 < gt.min() < -1.4 and 1.3 < gt.max() < 1.6  # parameters.cfg: -1.6..1.5
    formats.write_pfm(tmp_path / "gt.pfm", gt)
    assert formats.read_pfm(tmp_path / "gt.pfm").tobytes() == gt.tobytes()


def test_pfm_errors_name_file(tmp_path):
    bad = tmp_path / "notpfm.pfm"
    bad.write_bytes(b"P6\n2 2\n255\n" + bytes(12))
    with pytest.raises(formats.LightFieldError, match=r"notpfm\.pfm: not a PFM"):
        formats.read_pfm(bad)
    good = tmp_path / "t.pfm"
    formats.write_pfm(good, np.ones((8, 8), np.float32))
    truncated = tmp_path / "trunc.pfm"
    truncated.write_bytes(good.read_bytes()[:-10])
    with pytest.raises(formats.LightFieldError, match=r"trunc\.pfm: truncated PFM: 8x8x1 needs 256"):
        formats.read_pfm(truncated)
    with pytest.raises(formats.LightFieldError, match="not found"):
        formats.read_pfm(tmp_path / "absent.pfm")


# ------------------------------------------------------------ parameters.cfg

def test_parameters_cotton(cotton):
    p = cotton.params
    assert (p.disp_min, p.disp_max) == (-1.6, 1.5)
    assert p.baseline_mm == 25.0 and p.focal_length_mm == 100.0
    assert p.image_resolution_x_px == 512 and p.num_cams_x == 9
    assert p.scene == "cotton" and p.category == "training"
    assert cotton.disparity_range() == (-1.6, 1.5)


def test_missing_cfg_falls_back_to_gt(data_dir, tmp_path):
    """A scene without parameters.cfg (a user's own capture) takes its range from
    the GT: a cfg-less copy of antinous."""
    import shutil

    source = data_dir / "additional" / "antinous"
    copy = tmp_path / "antinous"
    shutil.copytree(source, copy, ignore=shutil.ignore_patterns(hci.CFG_FILE))
    assert not (copy / hci.CFG_FILE).exists()
    lf = lightfield.read_light_field(copy)
    assert lf.params.disp_min is None
    lo, hi = lf.disparity_range()
    assert lo == float(lf.gt_disp.min()) and hi == float(lf.gt_disp.max())
    with_cfg = lightfield.read_light_field(source).disparity_range()
    assert with_cfg != (lo, hi) and with_cfg == (-3.3, 2.8)     # parameters.cfg wins


def test_bad_cfg_value(tmp_path):
    cfg = tmp_path / "parameters.cfg"
    cfg.write_text("[meta]\ndisp_min = low\n")
    with pytest.raises(formats.LightFieldError, match=r"parameters\.cfg: disp_min = 'low'"):
        formats.read_parameters(cfg)


# ------------------------------------------------------------------- scenes

def test_find_scene_across_categories(data_dir):
    assert data_folder.find_scene("cotton", data_dir) == data_dir / "training" / "cotton"
    assert data_folder.find_scene("backgammon", data_dir) == data_dir / "stratified" / "backgammon"
    assert data_folder.find_scene("training/dino", data_dir) == data_dir / "training" / "dino"
    scenes = data_folder.list_scenes(data_dir)
    assert {"antinous", "cotton", "dino", "backgammon", "kitchen"} <= set(scenes)


def test_unknown_scene_lists_scenes(data_dir):
    with pytest.raises(formats.LightFieldError, match=r"unknown scene 'boxs'.*antinous.*cotton"):
        data_folder.find_scene("boxs", data_dir)


def test_missing_benchmark_scene_says_where_and_how(data_dir, tmp_path):
    with pytest.raises(formats.LightFieldError) as info:
        data_folder.find_scene("boxes", data_dir)
    message = str(info.value)
    assert message.startswith(f"scene 'boxes' is an HCI benchmark training scene that this data "
                              f"folder lacks: expected at {data_dir / 'training' / 'boxes'} "
                              "(does not exist)")
    assert hci.BENCHMARK_URL in message and "antinous, backgammon, cotton" in message
    # A folder in the right place but without views says so.
    (tmp_path / "stratified" / "dots").mkdir(parents=True)
    with pytest.raises(formats.LightFieldError, match=r"stratified/dots \(has no input_CamNNN\.png"):
        data_folder.find_scene("dots", tmp_path)
    # Once laid out like the benchmark, the same name resolves.
    standin = tmp_path / "training" / "boxes"
    standin.mkdir(parents=True)
    (standin / "input_Cam040.png").write_bytes(b"")
    assert data_folder.find_scene("boxes", tmp_path) == standin
    assert sum(len(v) for v in hci.BENCHMARK_SCENES.values()) == 28


def test_cross_views_loaded(cotton):
    assert len(cotton.views) == 17
    assert cotton.row_stack().shape == (9, 512, 512, 3)
    np.testing.assert_array_equal(cotton.row_stack()[4], cotton.col_stack()[4])
    np.testing.assert_array_equal(
        cotton.views[(4, 0)],
        iio.imread(data_folder.find_scene("cotton", cotton.path.parents[1]) / "input_Cam036.png")[..., :3])
    assert set(cotton.masks) == {"discontinuities", "planes", "smooth_surfaces"}


def test_view_subset_and_missing_views_named(data_dir, tmp_path):
    lf = lightfield.read_light_field(data_dir / "training" / "cotton", views=[(4, 4), (0, 4)])
    assert sorted(lf.views) == [(0, 4), (4, 4)]
    with pytest.raises(formats.LightFieldError, match=r"missing 64 view\(s\): input_Cam000\.png"):
        lightfield.read_light_field(data_dir / "training" / "cotton", views="all")
    scene = tmp_path / "broken"
    shutil.copytree(data_dir / "training" / "cotton", scene)
    (scene / "input_Cam013.png").unlink()
    with pytest.raises(formats.LightFieldError, match=r"broken: missing 1 view\(s\): input_Cam013\.png"):
        lightfield.read_light_field(scene)


def test_wrong_image_size_named(data_dir, tmp_path):
    scene = tmp_path / "resized"
    shutil.copytree(data_dir / "training" / "dino", scene)
    iio.imwrite(scene / "input_Cam044.png", np.zeros((500, 512, 3), np.uint8))
    with pytest.raises(formats.LightFieldError, match=r"input_Cam044\.png: image size 512x500"):
        lightfield.read_light_field(scene)


def test_lytro_capture(lytro_dir):
    lf = lightfield.read_light_field(lytro_dir)
    assert lf.shape == (383, 552) and len(lf.views) == 17 and lf.gt_disp is None
    np.testing.assert_array_equal(lf.views[(0, 4)], iio.imread(lytro_dir / "2067_01_05.png")[..., :3])
    np.testing.assert_array_equal(lf.row_stack()[8], iio.imread(lytro_dir / "2067_05_09.png")[..., :3])


def test_capture_missing_view_named(tmp_path, lytro_dir):
    folder = tmp_path / "cap"
    shutil.copytree(lytro_dir, folder)
    (folder / "2067_05_01.png").unlink()
    with pytest.raises(formats.LightFieldError, match=r"missing 1 view\(s\): 2067_05_01\.png"):
        lightfield.read_light_field(folder)


def test_cross_view_order():
    views = lightfield.cross_views()
    assert views[:9] == [(4, c) for c in range(9)] and views[9:] == [(r, 4) for r in range(9)]


def test_a_capture_grid_is_read_around_its_own_centre(tmp_path, small_weights):
    """An 11x11 capture is read as its 9x9 centre (centre view 06_06), the
    same views as that crop saved alone, and predicts the same map; 7x7 and
    even grids are refused."""
    import imageio.v3 as iio

    import epi_orm_keras

    rng = np.random.default_rng(0)
    big, crop = tmp_path / "big", tmp_path / "crop"
    big.mkdir()
    crop.mkdir()
    for r in range(1, 12):
        for c in range(1, 12):
            view = rng.integers(0, 256, (12, 14, 3), dtype=np.uint8)
            iio.imwrite(big / f"0001_{r:02d}_{c:02d}.png", view)
            if 2 <= r <= 10 and 2 <= c <= 10:
                iio.imwrite(crop / f"0001_{r - 1:02d}_{c - 1:02d}.png", view)
    a, b = lightfield.read_light_field(big), lightfield.read_light_field(crop)
    assert a.files[(4, 4)].name == "0001_06_06.png" and b.files[(4, 4)].name == "0001_05_05.png"
    assert sorted(a.views) == sorted(b.views)
    for key in a.views:
        np.testing.assert_array_equal(a.views[key], b.views[key])
    model = epi_orm_keras.load(small_weights)
    maps = [epi_orm_keras.predict(model, folder, precision="fp32", progress=False).disparity
            for folder in (big, crop)]
    np.testing.assert_array_equal(*maps)
    small = tmp_path / "small"
    small.mkdir()
    for r in range(1, 8):
        for c in range(1, 8):
            iio.imwrite(small / f"0001_{r:02d}_{c:02d}.png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(formats.LightFieldError, match=r"a 7x7 grid of views; the network reads "
                                                      r"9 views per direction"):
        lightfield.read_light_field(small)
    for c in range(1, 12):
        (big / f"0001_11_{c:02d}.png").unlink()
    for r in range(1, 11):
        (big / f"0001_{r:02d}_11.png").unlink()
    with pytest.raises(formats.LightFieldError, match="a 10x10 grid of views has no centre view"):
        lightfield.read_light_field(big)
