import numpy as np
import pytest

from epi_orm_keras import epi
from epi_orm_keras.config import PatchConfig


def _hand_patch_x(rows, y, x, m=14):
    """Horizontal patch sliced by hand with explicit edge clamping."""
    cols = np.clip(np.arange(x - m, x + m + 1), 0, rows.shape[2] - 1)
    return rows[:, y, cols, :].astype(np.float32) * np.float32(1 / 255)


def _hand_patch_y(cols_views, y, x, m=14):
    rows = np.clip(np.arange(y - m, y + m + 1), 0, cols_views.shape[1] - 1)
    return cols_views[:, rows, x, :].astype(np.float32) * np.float32(1 / 255)


def test_patches_equal_hand_slices_on_cotton(cotton):
    stacks = epi.stacks_from_light_field(cotton, PatchConfig())
    rows, cols = cotton.row_stack(), cotton.col_stack()
    ys = np.array([14, 300, 497, 0, 5, 511, 511, 0])
    xs = np.array([14, 123, 497, 0, 511, 3, 511, 250])
    px, py = epi.cut_patch_pairs(stacks, ys, xs)
    assert px.shape == py.shape == (8, 9, 29, 3) and px.dtype == np.float32
    # Interior pixels: plain slices exactly as the original training code
    # (np.float32((1/255) * patch) on float32 patches).
    scale = np.float32(1 / 255)
    np.testing.assert_array_equal(px[1], rows[:, 300, 123 - 14:123 + 15, :].astype(np.float32) * scale)
    np.testing.assert_array_equal(py[1], cols[:, 300 - 14:300 + 15, 123, :].astype(np.float32) * scale)
    for i, (y, x) in enumerate(zip(ys, xs)):
        np.testing.assert_array_equal(px[i], _hand_patch_x(rows, y, x))
        np.testing.assert_array_equal(py[i], _hand_patch_y(cols, y, x))
    # Border: the corner patch repeats the edge column.
    np.testing.assert_array_equal(px[3][:, :15], np.repeat(px[3][:, 14:15], 15, axis=1))


def test_float_stacks_are_clipped():
    views = np.full((9, 40, 40, 3), 300.0, dtype=np.float32)
    views[:, :, :20] = -5.0
    stacks = epi.make_stacks(views, views, 14, "top-first")
    px, py = epi.cut_patch_pairs(stacks, [20], [20])
    assert px.min() == 0.0 and px.max() == 1.0
    np.testing.assert_array_equal(px[0, :, :14], 0.0)
    np.testing.assert_array_equal(px[0, :, 14:], 1.0)


def test_patch_layout_axes():
    """View axis first (left view / top view first), then position, then channel."""
    v, h, w = 9, 40, 50
    rows = np.zeros((v, h, w, 3), np.uint8)
    cols = np.zeros((v, h, w, 3), np.uint8)
    for k in range(v):
        rows[k] = k
        cols[k] = 10 * k
    rows[..., 1] = np.arange(w)[None, None, :]
    cols[..., 1] = np.arange(h)[None, :, None]
    stacks = epi.make_stacks(rows, cols, 14, "top-first")
    px, py = epi.cut_patch_pairs(stacks, [20], [25])
    np.testing.assert_array_equal(np.rint(px[0, :, 0, 0] * 255), np.arange(9))
    np.testing.assert_array_equal(np.rint(px[0, 0, :, 1] * 255), np.arange(11, 40))
    np.testing.assert_array_equal(np.rint(py[0, :, 0, 0] * 255), 10 * np.arange(9))
    np.testing.assert_array_equal(np.rint(py[0, 0, :, 1] * 255), np.arange(6, 35))


def test_iterator_covers_every_pixel_in_bounded_chunks(synthetic_small):
    stacks = epi.stacks_from_light_field(synthetic_small, PatchConfig())
    seen = np.zeros(stacks.shape, dtype=int)
    direct = {}
    for ys, xs, px, py in epi.iter_patch_pairs(stacks, chunk_size=1000):
        assert len(ys) <= 1000 and px.shape == (len(ys), 9, 29, 3)
        seen[ys, xs] += 1
        if 0 in ys:
            direct.update({(int(y), int(x)): p for y, x, p in zip(ys, xs, px)})
    np.testing.assert_array_equal(seen, 1)
    ref, _ = epi.cut_patch_pairs(stacks, [0], [7])
    np.testing.assert_array_equal(direct[(0, 7)], ref[0])


def test_region_iterator():
    chunks = list(epi.iter_pixel_chunks((10, 10), 7, region=(2, 5, 3, 6)))
    ys = np.concatenate([c[0] for c in chunks])
    xs = np.concatenate([c[1] for c in chunks])
    assert [len(c[0]) for c in chunks] == [7, 2]
    np.testing.assert_array_equal(ys, np.repeat([2, 3, 4], 3))
    np.testing.assert_array_equal(xs, np.tile([3, 4, 5], 3))


def test_out_of_range_centres_rejected():
    stacks = epi.make_stacks(np.zeros((9, 30, 30, 3), np.uint8), np.zeros((9, 30, 30, 3), np.uint8), 14, "top-first")
    with pytest.raises(ValueError, match=r"x in \[30, 30\] for a 30x30"):
        epi.cut_patch_pairs(stacks, [1], [30])


def test_patch_config_margin():
    assert PatchConfig().margin == 14 and PatchConfig().shape == (9, 29, 3)
    with pytest.raises(ValueError, match="width must be a positive odd number, got 28"):
        PatchConfig(width=28)
