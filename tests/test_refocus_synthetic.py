import numpy as np
import pytest
from oracles import warp_error

from epi_orm_keras import refocus, synthetic
from epi_orm_keras.lightfield import cross_views


def _side_views(lf):
    return [k for k in lf.views if k != (4, 4)]


def test_cotton_warp_pins_disparity_sign(cotton):
    centre = cotton.centre.astype(np.float32)
    inner = (slice(15, -15), slice(15, -15))
    per_view = {}
    for key in _side_views(cotton):
        warped = refocus.warp_to_centre(cotton.views[key], cotton.gt_disp, *key)
        per_view[key] = np.abs(warped - centre)[inner].mean()
    assert max(per_view.values()) < 1.5, per_view
    assert warp_error(cotton, cotton.gt_disp) < 1.0           # measured 0.73
    assert warp_error(cotton, -cotton.gt_disp) > 4.0          # measured 4.01
    outer = [(0, 4), (8, 4), (4, 0), (4, 8)]
    wrong_outer = np.mean([np.abs(refocus.warp_to_centre(cotton.views[k], -cotton.gt_disp, *k)
                                  - centre)[inner].mean() for k in outer])
    assert wrong_outer > 5.0                                           # measured 5.6


def test_refocused_cotton_keeps_warp_low(cotton):
    for alpha in (-0.9, 0.6):
        lf = refocus.refocus_light_field(cotton, alpha)
        np.testing.assert_allclose(lf.gt_disp, cotton.gt_disp - np.float32(alpha))
        assert warp_error(lf, lf.gt_disp, border=20) < 1.5
        assert warp_error(lf, cotton.gt_disp, border=20) > 2.0


def test_shift_view_matches_sample_bilinear(rng):
    image = rng.random((20, 30, 3)).astype(np.float32) * 255
    out = refocus.shift_view(image, 1.3, -2.6)
    yy, xx = np.meshgrid(np.arange(20), np.arange(30), indexing="ij")
    np.testing.assert_allclose(out, refocus.sample_bilinear(image, yy + 1.3, xx - 2.6), atol=1e-3)
    # Hand-computed: a horizontal ramp shifted by 0.25 px.
    ramp = np.tile(np.arange(5, dtype=np.float32), (2, 1))[..., None]
    np.testing.assert_allclose(refocus.shift_view(ramp, 0, 0.25)[0, :, 0], [0.25, 1.25, 2.25, 3.25, 4])


def test_fronto_parallel_plane_refocused_to_zero():
    cfg = synthetic.SyntheticConfig(height=64, width=80, n_planes=0, slanted_fraction=0.0)
    lf = synthetic.generate_light_field(3, cfg)
    d0 = float(lf.gt_disp[0, 0])
    np.testing.assert_allclose(lf.gt_disp, d0, atol=1e-6)
    assert abs(d0) > 0.3
    focused = refocus.refocus_light_field(lf, d0)
    centre = focused.views[(4, 4)]
    inner = (slice(16, -16), slice(16, -16))
    for key in _side_views(focused):
        diff = np.abs(focused.views[key] - centre)[inner]
        assert diff.mean() < 1.5 and np.percentile(diff, 99) < 8, (key, diff.mean())
    before = np.mean([np.abs(lf.views[k].astype(np.float32) - lf.views[(4, 4)])[inner].mean()
                      for k in _side_views(lf)])
    assert before > 5.0


def test_refocus_schedule():
    np.testing.assert_allclose(refocus.refocus_schedule(-1.6, 1.5, 8), np.linspace(-1.6, 1.5, 8))
    np.testing.assert_array_equal(refocus.refocus_schedule(-1, 1, 0), [0.0])
    assert refocus.refocus_schedule(-1, 1, 10)[[0, -1]].tolist() == [-1.0, 1.0]
    with pytest.raises(ValueError, match="n_levels must be >= 0, got -1"):
        refocus.refocus_schedule(-1, 1, -1)


def test_synthetic_warp_like_cotton(synthetic_small):
    lf = synthetic_small
    visible = ~lf.masks["occlusion"]
    assert 0.5 < visible.mean() < 0.99
    assert warp_error(lf, lf.gt_disp, border=0, mask=visible) < 1.5
    assert warp_error(lf, -lf.gt_disp, border=0, mask=visible) > 4.0
    # Occluded pixels really are worse: the mask is not arbitrary.
    assert warp_error(lf, lf.gt_disp, border=0, mask=~visible) > 2.0


def test_synthetic_properties():
    cfg = synthetic.SyntheticConfig(height=64, width=72, n_planes=3, min_size=15, max_size=40)
    a = synthetic.generate_light_field(11, cfg)
    b = synthetic.generate_light_field(11, cfg)
    c = synthetic.generate_light_field(12, cfg)
    np.testing.assert_array_equal(a.gt_disp, b.gt_disp)
    np.testing.assert_array_equal(a.views[(0, 4)], b.views[(0, 4)])
    assert not np.array_equal(a.gt_disp, c.gt_disp)
    assert sorted(a.views) == sorted(set(cross_views()))
    assert a.gt_disp.min() >= -3.5 and a.gt_disp.max() <= 3.5
    # Sub-pixel disparities and slanted planes: many distinct values.
    assert len(np.unique(np.round(a.gt_disp, 4))) > 50
    full = synthetic.generate_light_field(11, synthetic.SyntheticConfig(
        height=32, width=32, n_planes=1, min_size=10, max_size=20, views="all"))
    assert len(full.views) == 81


def test_synthetic_textures_from_images(cotton):
    cfg = synthetic.SyntheticConfig(height=64, width=64, n_planes=2, min_size=20, max_size=40)
    texture = cotton.centre
    lf = synthetic.generate_light_field(5, cfg, textures=[texture])
    values = set(np.unique(lf.views[(4, 4)]).tolist())
    assert values <= set(range(256)) and len(values) > 30
    visible = ~lf.masks["occlusion"]
    assert warp_error(lf, lf.gt_disp, border=0, mask=visible) < 1.5


def test_slanted_plane_gt_is_planar():
    cfg = synthetic.SyntheticConfig(height=50, width=60, n_planes=0, slanted_fraction=1.0)
    lf = synthetic.generate_light_field(2, cfg)
    yy, xx = np.meshgrid(np.arange(50), np.arange(60), indexing="ij")
    design = np.stack([np.ones(yy.size), yy.ravel(), xx.ravel()], axis=1)
    coef, res, *_ = np.linalg.lstsq(design, lf.gt_disp.ravel().astype(np.float64), rcond=None)
    assert np.abs(design @ coef - lf.gt_disp.ravel()).max() < 1e-5
    assert np.hypot(coef[1], coef[2]) > 0
