"""The HCI evaluation toolkit's metrics (toolkit.py) against a direct
transcription of its code (scipy where it used scipy and scikit-image 0.11),
hand-computed arrays, and cotton's published maps; depth and point clouds
(geometry.py) against cotton's gt_depth_lowres.pfm."""

import numpy as np
import pytest

from epi_orm_keras import formats, geometry, toolkit
from epi_orm_keras.formats import SceneParameters

scipy_ndimage = pytest.importorskip("scipy.ndimage")
scipy_signal = pytest.importorskip("scipy.signal")

PARAMS = SceneParameters(focal_length_mm=100.0, sensor_size_mm=35.0, baseline_mm=25.0,
                         focus_distance_m=4.25, image_resolution_x_px=48,
                         image_resolution_y_px=48, disp_min=-2.0, disp_max=2.0)


# --- a transcription of the toolkit (Python 2 code, numpy/scipy calls as written there)

def _sk_scharr(image, kernel):
    result = scipy_ndimage.convolve(np.asarray(image, float), kernel)
    result[0, :] = 0
    result[-1, :] = 0
    result[:, 0] = 0
    result[:, -1] = 0
    return result


H = np.array([[3, 10, 3], [0, 0, 0], [-3, -10, -3]]) / 16.0


def _ref_bumpiness(gt, algo, clip=0.05):
    diff = np.asarray(algo - gt, dtype="float64")
    dx = _sk_scharr(diff, H.T)
    dy = _sk_scharr(diff, H)
    dxx = _sk_scharr(dx, H.T)
    dxy = _sk_scharr(dx, H)
    dyy = _sk_scharr(dy, H)
    dyx = _sk_scharr(dy, H.T)
    return np.clip(np.sqrt(dxx ** 2 + dxy ** 2 + dyy ** 2 + dyx ** 2), 0, clip)


def _ref_disp2depth(p, disp):
    q = p.baseline_mm * p.focal_length_mm * max(p.image_resolution_x_px, p.image_resolution_y_px)
    return 1.0 / ((1000.0 * p.sensor_size_mm) * disp / q + (1.0 / p.focus_distance_m))


def _ref_normals(p, depth_map):
    h, w = np.shape(depth_map)
    zz = depth_map
    xx, yy = np.meshgrid(range(0, h), range(0, w))
    xx = (xx / (h - 1.0) * 0.5) * p.sensor_size_mm * zz / p.focal_length_mm
    yy = (yy / (w - 1.0) * 0.5) * p.sensor_size_mm * zz / p.focal_length_mm
    kernel = np.asarray([[3., 10., 3.], [0., 0., 0.], [-3., -10., -3.]]) / 64.
    conv = lambda a, k: scipy_signal.convolve2d(a, k, mode="same", boundary="wrap")  # noqa: E731
    dxdx, dydx, dzdx = conv(xx, kernel), conv(yy, kernel), conv(zz, kernel)
    dxdy, dydy, dzdy = conv(xx, kernel.T), conv(yy, kernel.T), conv(zz, kernel.T)
    n = np.full((h, w, 3), np.nan)
    n[:, :, 0] = dzdx * dxdy - dxdx * dzdy
    n[:, :, 1] = -(dydx * dzdy - dzdx * dydy)
    n[:, :, 2] = -(dxdx * dydy - dydx * dxdy)
    mag = np.sqrt(np.sum(np.square(n), axis=2))
    return n / np.dstack((mag, mag, mag))


def _ref_scores(algo, gt, masks, p):
    """{id: value} as the toolkit's get_score methods compute them."""
    b = np.zeros(gt.shape, bool)
    b[15:-15, 15:-15] = True
    out = {}
    valid = lambda m: ~(np.isposinf(m) + np.isneginf(m) + np.isnan(m))  # noqa: E731
    mask = b * valid(algo) * valid(gt)
    out["mse_100"] = np.average(np.square(gt - algo)[mask]) * 100
    for t in (0.01, 0.03, 0.07):
        with np.errstate(invalid="ignore"):
            bad = np.abs(algo - gt) > t
        m = b * valid(bad)
        out[("badpix_%0.3f" % t).replace(".", "")] = 100 * np.sum(bad[m]) / float(np.sum(m))
    diffs = np.abs(algo - gt) * 100
    m = b * valid(diffs) * valid(algo)
    ordered = np.sort(diffs[m])
    out["q_25_100"] = ordered[int(np.size(ordered) * 25 / 100.)]
    for name, key in (("mask_planes", "planes"), ("mask_smooth_surfaces", "contin_surfaces")):
        bump = _ref_bumpiness(gt, algo)
        m = masks[name] * b * valid(bump)
        out[f"bumpiness_{key}_100_0050"] = 100 * np.sum(bump[m]) / float(np.sum(m))
        na = _ref_normals(p, _ref_disp2depth(p, algo))
        ng = _ref_normals(p, _ref_disp2depth(p, gt))
        ang = np.degrees(np.arccos(np.clip(np.sum(na * ng, axis=2), -1., 1.)))
        m = masks[name] * b * valid(algo) * valid(ang)
        out[f"mae_{key}"] = np.median(ang[m])
    with np.errstate(invalid="ignore"):
        bad = np.abs(algo - gt) > 0.07
    m = masks["mask_discontinuities"] * b
    out["discontinuities_0070_lowres"] = 100 * np.sum(bad[m]) / float(np.sum(m))
    with np.errstate(invalid="ignore"):
        fat = (gt - algo) < -0.15
        thin = (gt - algo) > 0.15
    m = masks["mask_fine_surrounding"] * b
    out["fine_fattening_0150_lowres"] = 100 * np.sum(fat * m) / float(np.sum(m))
    m = masks["mask_fine"] * b
    out["fine_thinning_0150_lowres"] = 100 * np.sum(thin * m) / float(np.sum(m))
    return out


def _scene(seed=0, size=48):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:size, :size] / size
    gt = 0.8 * xx - 0.5 * yy + 0.3 * np.sin(6 * xx)
    gt[size // 3:, size // 2:] += 0.9                          # a depth edge
    algo = gt + rng.normal(0, 0.06, gt.shape)
    algo[20:23, 20:23] = np.nan                                  # holes count as the toolkit counts them
    names = ("mask_planes", "mask_smooth_surfaces", "mask_discontinuities", "mask_fine",
             "mask_fine_surrounding")
    masks = {n: rng.random(gt.shape) > 0.5 for n in names}
    return algo, gt, masks


def test_every_photorealistic_metric_equals_the_toolkits_formula():
    algo, gt, masks = _scene()
    ours = {s.id: s.value for s in toolkit.scene_scores(algo, gt, "somescene", PARAMS, masks)}
    reference = _ref_scores(algo, gt, masks, PARAMS)
    assert sorted(ours) == sorted(reference)
    for key, value in reference.items():
        assert ours[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key


def test_scharr_matches_scikit_image_011_by_hand():
    image = np.zeros((5, 5))
    image[2, 2] = 16.0
    h = toolkit.scharr_h(image)
    # a convolution: the kernel's first row lands on the row above the spike
    expected = np.zeros((5, 5))
    expected[1, 1:4] = [3, 10, 3]
    expected[3, 1:4] = [-3, -10, -3]
    np.testing.assert_array_equal(h, expected)
    ramp = np.tile(np.arange(6.0), (6, 1))                       # x ramp: reflect at the edges
    v = toolkit.scharr_v(ramp)
    np.testing.assert_array_equal(v[1:-1, 1:-1], np.full((4, 4), 2.0))
    assert (v[0] == 0).all() and (v[:, -1] == 0).all()          # the border set to 0


def test_badpix_counts_holes_as_good_and_mse_drops_them():
    """The 10x10 interior of a 40x40 map: 50 NaN pixels, one 1 px off."""
    gt = np.zeros((40, 40))
    algo = np.zeros((40, 40))
    algo[15:20, 15:25] = np.nan
    algo[22, 22] = 1.0
    scores = {s.id: s.value for s in toolkit.scene_scores(algo, gt, "x", PARAMS, {})}
    assert scores["badpix_0070"] == pytest.approx(1.0)          # 1 of 100: a hole is not bad
    assert scores["mse_100"] == pytest.approx(2.0)              # 100 x 1 / 50 finite pixels
    assert toolkit.bad_pix_series(algo, gt, [0.07])[0] == pytest.approx(98.0)
    assert toolkit.bad_pix_series(algo, gt, [0.07], penalize_missing=True)[0] == \
        pytest.approx(49.0)


def test_stratified_backgammon_by_hand():
    gt = np.zeros((40, 40))
    gt[:, 14] = 1.0                                              # the foreground column the toolkit reads
    gt[:, 29] = -1.0                                             # the background column (W - 11)
    algo = np.zeros((40, 40))
    algo[15:25, 15:20] = 0.6                                     # > half-way to the foreground
    masks = {"mask_foreground_fattening": np.zeros((40, 40), bool),
             "mask_foreground_thinning": np.zeros((40, 40), bool)}
    masks["mask_foreground_fattening"][15:25, 15:25] = True
    masks["mask_foreground_thinning"][15:25, 15:25] = True
    scores = {s.id: s for s in toolkit.scene_scores(algo, gt, "backgammon", PARAMS, masks)}
    assert scores["backgammon_fattening_0070_lowres"].value == pytest.approx(50.0)
    assert scores["backgammon_thinning_0070_lowres"].value == pytest.approx(0.0)
    assert scores["badpix_0070_lowres"].name == "BadPix(0.07) (low res)"


def test_missed_dots_by_hand():
    gt = np.zeros((40, 40))
    boxes = np.zeros((40, 40), np.int64)
    boxes[:, :20], boxes[:, 20:] = 1, 2
    dots = np.zeros((40, 40), np.int64)
    dots[5:8, 5:8] = 1
    dots[5:8, 25:28] = 1
    algo = gt.copy()
    algo[5:8, 25:28] = 1.0                                       # the dot of box 2 missed
    masks = {"mask_boxes": boxes, "mask_dots_by_size": dots,
             "mask_background": np.ones((40, 40), bool)}
    scores = {s.id: s.value for s in toolkit.scene_scores(algo, gt, "dots", PARAMS, masks)}
    assert scores["missed_dots_50_0400_lowres"] == pytest.approx(50.0)


def test_cotton_published_maps_score_as_their_authors_report(data_dir):
    maps = data_dir.parent / "method_maps"
    if not maps.is_dir():
        pytest.skip(f"published maps not found at {maps}")
    cotton = data_dir / "training" / "cotton"
    gt = formats.read_pfm(cotton / "gt_disp_lowres.pfm")
    params = formats.read_parameters(cotton / "parameters.cfg")
    masks = toolkit.read_masks(cotton)
    epinet = np.full(gt.shape, np.nan, np.float32)
    epinet[11:501, 11:501] = formats.read_pfm(maps / "epinet" / "cotton.pfm")
    fast = formats.read_pfm(maps / "fastlfnet" / "disp_maps" / "cotton.pfm")
    for algo, (bp, mse) in ((epinet, (0.51, 0.266)), (fast, (0.714, 0.322))):
        ours = {s.id: s.value for s in toolkit.scene_scores(algo, gt, "cotton", params, masks)}
        assert round(ours["badpix_0070"], 2) == pytest.approx(bp, abs=0.006)
        assert round(ours["mse_100"], 3) == pytest.approx(mse, abs=0.0006)
        full = {**{n: np.zeros(gt.shape, bool) for n in ("mask_fine", "mask_fine_surrounding")},
                **masks}
        reference = _ref_scores(algo, gt, full, params)
        for key in ours:
            assert ours[key] == pytest.approx(reference[key], rel=1e-6), key


def test_cotton_gt_disparity_converts_to_its_gt_depth(data_dir):
    cotton = data_dir / "training" / "cotton"
    params = formats.read_parameters(cotton / "parameters.cfg")
    depth = geometry.disparity_to_depth(formats.read_pfm(cotton / "gt_disp_lowres.pfm"), params)
    published = formats.read_pfm(cotton / "gt_depth_lowres.pfm")
    relative = np.abs(depth - published) / published
    assert np.mean(relative < 1e-3) >= 0.999 and np.mean(relative < 1e-4) > 0.98


def test_normals_and_point_cloud_match_the_toolkit(tmp_path):
    algo, gt, _ = _scene(1)
    depth = geometry.disparity_to_depth(gt, PARAMS)
    np.testing.assert_allclose(depth, _ref_disp2depth(PARAMS, gt), rtol=1e-12)
    np.testing.assert_allclose(geometry.depth_normals(depth, PARAMS), _ref_normals(PARAMS, depth),
                               rtol=1e-9, atol=1e-12)
    colours = np.random.default_rng(0).integers(0, 256, gt.shape + (3,))
    points = geometry.point_cloud(algo, PARAMS, colours)
    assert points.shape == (gt.size - 9, 6)                      # the 9 NaN pixels dropped
    # the toolkit's convert() for pixel (row 0, col 1): xx from columns, yy from rows
    b = PARAMS.baseline_mm * PARAMS.focal_length_mm * 48
    z = (b * 4250.0) / (algo[0, 1] * 4250.0 * PARAMS.sensor_size_mm + b)
    x = (1 / 47.0 - 0.5) * PARAMS.sensor_size_mm * z / PARAMS.focal_length_mm
    y = (0 / 47.0 - 0.5) * PARAMS.sensor_size_mm * z / PARAMS.focal_length_mm
    np.testing.assert_allclose(points[1, :3], [x, -y, -z])
    np.testing.assert_array_equal(points[1, 3:], colours[0, 1])
    path = geometry.write_ply(tmp_path / "c.ply", points)
    back = geometry.read_ply(path)
    np.testing.assert_allclose(back[:, :3], points[:, :3], rtol=1e-6)
    np.testing.assert_array_equal(back[:, 3:], points[:, 3:])
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\nelement vertex")
