"""The self-supervised photometric loss: minimal at the true disparity, gradient towards it."""

import numpy as np
import pytest

from epi_orm_keras.config import PatchConfig
from epi_orm_keras import epi, synthetic
from experiments.photometric import loss as losses


@pytest.fixture(scope="module")
def textured_patches():
    """Patch pairs of a synthetic light field (exact GT): a grid of pixels and
    every pixel the generator marks as occluded in some view."""
    lf = synthetic.generate_light_field(3, synthetic.SyntheticConfig(height=96, width=96))
    stacks = epi.stacks_from_light_field(lf, PatchConfig())
    ys, xs = np.mgrid[20:76:3, 20:76:3]
    near = np.zeros(lf.shape, bool)
    near[20:76, 20:76] = lf.masks["occlusion"][20:76, 20:76]
    ys = np.concatenate([ys.ravel(), np.nonzero(near)[0]])
    xs = np.concatenate([xs.ravel(), np.nonzero(near)[1]])
    px, py = epi.cut_patch_pairs(stacks, ys, xs)
    occluded = lf.masks["occlusion"][ys, xs] > 0
    return px, py, lf.gt_disp[ys, xs].astype(np.float32), occluded


def _error(px, py, d, threshold=losses.DEFAULT_TEXTURE_THRESHOLD):
    import keras

    return keras.ops.convert_to_numpy(losses.photometric_error(px, py, np.asarray(d, np.float32),
                                                               threshold))


def test_sampling_along_the_epi_line_is_linear_interpolation():
    rng = np.random.default_rng(0)
    patch = rng.random((2, 9, 29, 3)).astype(np.float32)
    d = np.array([0.25, -1.5], np.float32)
    import keras

    got = keras.ops.convert_to_numpy(losses.sample_along_epi(patch, d))
    for b in range(2):
        for v in range(9):
            pos = np.clip(14 - d[b] * (v - 4), 0, 28)
            lo = int(np.floor(pos))
            hi = min(lo + 1, 28)
            want = (1 - (pos - lo)) * patch[b, v, lo] + (pos - lo) * patch[b, v, hi]
            np.testing.assert_allclose(got[b, v], want, rtol=1e-6, atol=1e-6)


def test_loss_is_smallest_at_the_true_disparity(textured_patches):
    px, py, gt, occluded = textured_patches
    keep = ~occluded & (_error(px, py, gt, threshold=1e-9) >= 0)
    offsets = np.round(np.arange(-1.0, 1.0001, 0.05), 2)
    table = np.stack([_error(px, py, gt + o) for o in offsets])             # (offsets, N)
    weighted = table[:, keep].max(axis=0) > 0                                # textured pixels
    best = offsets[np.argmin(table[:, keep][:, weighted], axis=0)]
    assert weighted.sum() > 100
    assert np.mean(np.abs(best) <= 0.1) > 0.85, np.histogram(best, bins=8)


def test_gradient_points_towards_the_true_disparity(textured_patches):
    import keras

    if keras.backend.backend() != "tensorflow":
        pytest.skip("the gradient is taken with TensorFlow's tape")
    import tensorflow as tf

    px, py, gt, occluded = textured_patches
    signs = {}
    for offset in (-0.4, 0.4):
        d = tf.Variable(gt + np.float32(offset))
        with tf.GradientTape() as tape:
            error = tf.reduce_sum(losses.photometric_error(px, py, d))
        grad = tape.gradient(error, d).numpy()
        signs[offset] = np.sign(grad[~occluded & (grad != 0)])
    # Above the truth the loss rises with d, below it falls: descent moves d towards gt.
    assert np.mean(signs[0.4] > 0) > 0.85 and np.mean(signs[-0.4] < 0) > 0.85, \
        (np.mean(signs[0.4] > 0), np.mean(signs[-0.4] < 0))


def test_better_half_epi_helps_at_occlusions(textured_patches):
    """At pixels next to an occluder, the better half-EPI's minimum lies nearer
    the truth than that of the whole EPI's mean error."""
    import keras

    px, py, gt, occluded = textured_patches
    px, py, gt = px[occluded], py[occluded], gt[occluded]
    offsets = np.round(np.arange(-1.0, 1.0001, 0.05), 2)

    def whole_epi(d):
        total = 0
        for patch in (px, py):
            samples = keras.ops.convert_to_numpy(losses.sample_along_epi(patch, d))
            total = total + np.abs(samples - patch[:, 4, 14][:, None]).mean(axis=(1, 2))
        return total

    halves = offsets[np.argmin(np.stack([_error(px, py, gt + o) for o in offsets]), axis=0)]
    whole = offsets[np.argmin(np.stack([whole_epi(gt + o) for o in offsets]), axis=0)]
    assert len(gt) > 20
    assert np.mean(np.abs(halves)) < np.mean(np.abs(whole)), (np.mean(np.abs(halves)),
                                                              np.mean(np.abs(whole)))


def test_flat_patches_get_no_weight():
    flat = np.full((3, 9, 29, 3), 0.5, np.float32)
    assert np.all(_error(flat, flat, np.array([0.0, 1.0, -2.0])) == 0)


def test_training_loss_is_mae_with_gt_and_photometric_without(textured_patches):
    import keras

    px, py, gt, _ = textured_patches
    px, py, gt = px[:6], py[:6], gt[:6]
    pred = (gt + np.float32(0.3)).reshape(-1, 1, 1, 1)
    loss = losses.PhotometricWhereUnlabelled(weight=2.0)
    labels = gt.reshape(-1, 1, 1, 1).copy()
    labels[3:] = np.nan                               # the last three: no label
    got = keras.ops.convert_to_numpy(loss({"input_x": px, "input_y": py}, labels, pred))
    np.testing.assert_allclose(got[:3], np.abs(pred.ravel() - gt)[:3], rtol=1e-6)
    np.testing.assert_allclose(got[3:], 2.0 * _error(px, py, pred.ravel())[3:], rtol=1e-5)
    np.testing.assert_allclose(keras.ops.convert_to_numpy(loss([px, py], labels, pred)), got)
    again = losses.PhotometricWhereUnlabelled.from_config(loss.get_config())
    assert again.weight == 2.0 and again.texture_threshold == losses.DEFAULT_TEXTURE_THRESHOLD
