"""The 8 symmetries keep the disparity convention (the warp test with the
transformed label) and equal the patches of the transformed light field."""


import numpy as np
import pytest
from oracles import warp_error

from epi_orm_keras.config import PatchConfig
from epi_orm_keras import epi, symmetry


@pytest.mark.parametrize("name", ["mirror", "flip", "transpose"])
def test_geometric_augmentations_keep_the_warp_convention(cotton, name):
    """cotton transformed with its GT transformed alike: the warp error stays
    low with the right sign and high with the wrong one, as on cotton itself."""
    lf = getattr(symmetry, name)(cotton)
    assert warp_error(lf, lf.gt_disp) < 1.0
    assert warp_error(lf, -lf.gt_disp) > 4.0
    assert warp_error(lf, cotton.gt_disp) > 1.5      # the label must move with it


def test_patch_augmentations_equal_the_transformed_light_field(synthetic_small):
    lf = synthetic_small
    height, width = lf.shape
    ys, xs = np.mgrid[20:height - 20:7, 20:width - 20:5]
    ys, xs = ys.ravel(), xs.ravel()
    px, py = epi.cut_patch_pairs(epi.stacks_from_light_field(lf, PatchConfig()), ys, xs)
    cases = {"mirror": (symmetry.mirror_patches, ys, width - 1 - xs),
             "flip": (symmetry.flip_patches, height - 1 - ys, xs),
             "transpose": (symmetry.transpose_patches, xs, ys)}
    for name, (on_patches, ty, tx) in cases.items():
        moved = getattr(symmetry, name)(lf)
        want_x, want_y = epi.cut_patch_pairs(epi.stacks_from_light_field(moved, PatchConfig()), ty, tx)
        got_x, got_y = on_patches(px, py)
        np.testing.assert_array_equal(got_x, want_x, err_msg=name)
        np.testing.assert_array_equal(got_y, want_y, err_msg=name)
        np.testing.assert_array_equal(moved.gt_disp[ty, tx], lf.gt_disp[ys, xs], err_msg=name)



def test_symmetries_equal_the_transformed_light_fields(synthetic_small):
    """Each of the 8 symmetries (mirror, then flip, then transpose) on patch
    pairs equals the pair of the light field transformed alike at the image of
    the pixel, with the same GT there; all 8 differ; the identity is first."""
    lf = synthetic_small
    height, width = lf.shape
    ys, xs = np.mgrid[20:height - 20:9, 20:width - 20:6]
    ys, xs = ys.ravel(), xs.ravel()
    px, py = epi.cut_patch_pairs(epi.stacks_from_light_field(lf, PatchConfig()), ys, xs)
    assert len(set(symmetry.SYMMETRIES)) == 8 and symmetry.SYMMETRIES[0] == (False,) * 3
    assert symmetry.symmetry_name((True, False, True)) == "mirror+transpose"
    seen = []
    for flags in symmetry.SYMMETRIES:
        moved, ty, tx = lf, ys, xs
        if flags[0]:
            moved, tx = symmetry.mirror(moved), width - 1 - tx
        if flags[1]:
            moved, ty = symmetry.flip(moved), height - 1 - ty
        if flags[2]:
            moved, ty, tx = symmetry.transpose(moved), tx, ty
        want_x, want_y = epi.cut_patch_pairs(epi.stacks_from_light_field(moved, PatchConfig()), ty, tx)
        got_x, got_y = symmetry.apply_symmetry(px, py, flags)
        name = symmetry.symmetry_name(flags)
        np.testing.assert_array_equal(got_x, want_x, err_msg=name)
        np.testing.assert_array_equal(got_y, want_y, err_msg=name)
        np.testing.assert_array_equal(moved.gt_disp[ty, tx], lf.gt_disp[ys, xs], err_msg=name)
        assert not any(np.array_equal(got_x, x) and np.array_equal(got_y, y) for x, y in seen)
        seen.append((got_x, got_y))
