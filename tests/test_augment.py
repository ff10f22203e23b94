"""Augmentations keep the disparity convention (the warp test with the
transformed label) and equal the patches of the transformed light field."""

import dataclasses

import numpy as np
import pytest

from epi_orm_keras import augment, epi, refocus


@pytest.mark.parametrize("name", ["mirror", "flip", "transpose"])
def test_geometric_augmentations_keep_the_warp_convention(cotton, name):
    """cotton transformed with its GT transformed alike: the warp error stays
    low with the right sign and high with the wrong one, as on cotton itself."""
    lf = getattr(augment, name)(cotton)
    assert refocus.warp_error(lf, lf.gt_disp) < 1.0
    assert refocus.warp_error(lf, -lf.gt_disp) > 4.0
    assert refocus.warp_error(lf, cotton.gt_disp) > 1.5      # the label must move with it


def test_patch_augmentations_equal_the_transformed_light_field(synthetic_small):
    lf = synthetic_small
    height, width = lf.shape
    ys, xs = np.mgrid[20:height - 20:7, 20:width - 20:5]
    ys, xs = ys.ravel(), xs.ravel()
    px, py = epi.cut_patch_pairs(epi.stacks_from_light_field(lf), ys, xs)
    cases = {"mirror": (augment.mirror_patches, ys, width - 1 - xs),
             "flip": (augment.flip_patches, height - 1 - ys, xs),
             "transpose": (augment.transpose_patches, xs, ys)}
    for name, (on_patches, ty, tx) in cases.items():
        moved = getattr(augment, name)(lf)
        want_x, want_y = epi.cut_patch_pairs(epi.stacks_from_light_field(moved), ty, tx)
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
    px, py = epi.cut_patch_pairs(epi.stacks_from_light_field(lf), ys, xs)
    assert len(set(augment.SYMMETRIES)) == 8 and augment.SYMMETRIES[0] == (False,) * 3
    assert augment.symmetry_name((True, False, True)) == "mirror+transpose"
    seen = []
    for symmetry in augment.SYMMETRIES:
        moved, ty, tx = lf, ys, xs
        if symmetry[0]:
            moved, tx = augment.mirror(moved), width - 1 - tx
        if symmetry[1]:
            moved, ty = augment.flip(moved), height - 1 - ty
        if symmetry[2]:
            moved, ty, tx = augment.transpose(moved), tx, ty
        want_x, want_y = epi.cut_patch_pairs(epi.stacks_from_light_field(moved), ty, tx)
        got_x, got_y = augment.apply_symmetry(px, py, symmetry)
        name = augment.symmetry_name(symmetry)
        np.testing.assert_array_equal(got_x, want_x, err_msg=name)
        np.testing.assert_array_equal(got_y, want_y, err_msg=name)
        np.testing.assert_array_equal(moved.gt_disp[ty, tx], lf.gt_disp[ys, xs], err_msg=name)
        assert not any(np.array_equal(got_x, x) and np.array_equal(got_y, y) for x, y in seen)
        seen.append((got_x, got_y))

def test_augment_batch_is_seeded_and_photometric_changes_stay_in_range(synthetic_small):
    lf = synthetic_small
    ys, xs = np.mgrid[20:40:4, 20:40:4]
    px, py = epi.cut_patch_pairs(epi.stacks_from_light_field(lf), ys.ravel(), xs.ravel())
    a = augment.augment_batch(px, py, np.random.default_rng(1))
    b = augment.augment_batch(px, py, np.random.default_rng(1))
    np.testing.assert_array_equal(a[0], b[0])
    assert a[0].dtype == np.float32 and a[0].min() >= 0 and a[0].max() <= 1
    assert not np.array_equal(a[0], px)
    # Without geometric or photometric changes the batch comes back unchanged.
    still = augment.AugmentSettings(mirror=0, flip=0, transpose=0, gamma=(1, 1), gain=(1, 1),
                                    noise=0)
    same = augment.augment_batch(px, py, np.random.default_rng(1), still)
    np.testing.assert_allclose(same[0], px, atol=1e-7)
    # Always transpose, nothing else: the branches swap.
    swap = augment.augment_batch(px, py, np.random.default_rng(1),
                                 dataclasses.replace(still, transpose=1.0))
    np.testing.assert_allclose(swap[0], py, atol=1e-7)
    np.testing.assert_allclose(swap[1], px, atol=1e-7)



def test_augment_choices_symmetries_only_reindex(synthetic_small):
    """--augment symmetries: every sample is exactly one of its 8 symmetric
    copies (intensities untouched), all 8 occur; none is no augmentation;
    every choice of the flag has settings; a run saved when the flag was a
    switch reads as none/all."""
    from epi_orm_keras.config import AUGMENTATIONS, TrainConfig

    ys, xs = np.mgrid[8:56:3, 8:56:3]
    px, py = epi.cut_patch_pairs(epi.stacks_from_light_field(synthetic_small), ys.ravel(),
                                 xs.ravel())
    gx, gy = augment.augment_batch(px, py, np.random.default_rng(3),
                                   augment.settings_for("symmetries"))
    used = set()
    for i in range(len(px)):
        hits = [s for s in augment.SYMMETRIES
                if all(np.array_equal(got, want[0]) for got, want in zip(
                    (gx[i], gy[i]), augment.apply_symmetry(px[i:i + 1], py[i:i + 1], s)))]
        assert hits, i
        used.update(hits)
    assert len(used) == 8
    assert augment.settings_for("none") is None
    assert augment.settings_for("all") == augment.AugmentSettings()
    assert all(augment.settings_for(name) is not None for name in AUGMENTATIONS[1:])
    with pytest.raises(ValueError, match="augment must be one of"):
        augment.settings_for("rotate")
    assert TrainConfig(augment=True).augment == "all"
    assert TrainConfig(augment=False).augment == "none"


def test_patch_dataset_augments_as_a_function_of_the_step(synthetic_small):
    from epi_orm_keras import cache, sampling

    stacks = epi.stacks_from_light_field(synthetic_small)
    scenes = [[cache.CachedSource("s", 0.0, stacks, synthetic_small.gt_disp)]]
    plain = sampling.PatchDataset(scenes, 16, 4, seed=2)
    augmented = sampling.PatchDataset(scenes, 16, 4, seed=2, augment=augment.AugmentSettings())
    late = sampling.PatchDataset(scenes, 16, 1, seed=2, first_step=3,
                                 augment=augment.AugmentSettings())
    np.testing.assert_array_equal(augmented[3][0]["input_x"], late[0][0]["input_x"])
    np.testing.assert_array_equal(augmented[3][1], plain[3][1])        # labels unchanged
    assert not np.array_equal(augmented[3][0]["input_x"], plain[3][0]["input_x"])
