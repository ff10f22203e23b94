"""The batch stream (sampling.py): patches equal the cache's refocused
slices, and a batch is a function of (seed, step)."""

import numpy as np
import pytest

from epi_orm_keras import cache, refocus, sampling, synthetic


def test_sampled_patches_equal_refocused_slices(small_cache):
    loaded = cache.load_cache(small_cache, "top-first")
    train = loaded.train
    lf = synthetic.generate_light_field(1000, synthetic.SyntheticConfig(height=64, width=64))
    alphas = [level.alpha for level in train[0].levels]
    px, py, labels = sampling.sample_batch(train, np.random.default_rng(5), 32)
    _, level_ids, ys, xs = sampling.draw_indices(train, np.random.default_rng(5), 32)
    m = train[0].levels[0].stacks.margin             # the patch's half width
    assert ys.min() >= m and ys.max() < 64 - m and xs.min() >= m and xs.max() < 64 - m
    assert set(level_ids.tolist()) == {0, 1}
    for i in range(32):
        shifted = refocus.refocus_light_field(lf, alphas[level_ids[i]])
        rows = np.clip(np.rint(shifted.row_stack()), 0, 255).astype(np.uint8)
        cols = np.clip(np.rint(shifted.col_stack()), 0, 255).astype(np.uint8)
        y, x = ys[i], xs[i]
        scale = np.float32(1 / 255)      # the original's np.float32((1/255) * patch)
        np.testing.assert_array_equal(px[i], rows[:, y, x - m:x + m + 1].astype(np.float32) * scale)
        np.testing.assert_array_equal(py[i], cols[:, y - m:y + m + 1, x].astype(np.float32) * scale)
        assert labels[i, 0, 0, 0] == pytest.approx(lf.gt_disp[y, x] - alphas[level_ids[i]], abs=1e-6)


def test_patch_dataset_is_a_function_of_seed_and_step(small_cache):
    """Item i of a dataset starting at step k is batch k + i of the stream, in
    any order of access; another seed or stream gives other batches."""
    loaded = cache.load_cache(small_cache, "top-first")
    train = loaded.train
    whole = sampling.PatchDataset(train, batch_size=8, steps=6, seed=3)
    tail = sampling.PatchDataset(train, batch_size=8, steps=2, seed=3, first_step=4)
    later = [tail[1], tail[0]]
    for i, batch in ((5, later[0]), (4, later[1])):
        (inputs, labels), (inputs2, labels2) = whole[i], batch
        np.testing.assert_array_equal(inputs["input_x"], inputs2["input_x"])
        np.testing.assert_array_equal(inputs["input_y"], inputs2["input_y"])
        np.testing.assert_array_equal(labels, labels2)
    px, py, labels = sampling.sample_batch(train, np.random.default_rng([0, 3, 5]), 8)
    np.testing.assert_array_equal(whole[5][0]["input_x"], px)
    other_seed = sampling.PatchDataset(train, batch_size=8, steps=6, seed=4)
    other_stream = sampling.PatchDataset(train, 8, 6, seed=3, stream=sampling.BN_STREAM)
    assert not np.array_equal(other_seed[5][1], whole[5][1])
    assert not np.array_equal(other_stream[5][1], whole[5][1])
    assert len(whole) == 6
    # past its length the stream goes on (Keras reads one batch ahead): batch 6 is step 6's
    np.testing.assert_array_equal(whole[6][1], sampling.PatchDataset(train, 8, 7, seed=3)[6][1])
    with pytest.raises(IndexError, match="index -1 is negative"):
        whole[-1]
