
import h5py
import numpy as np
import pytest

from epi_orm_keras import cache, refocus, sources, synthetic


def test_cache_contents_and_stale_detection(small_cache, settings):
    loaded = cache.load_cache(small_cache, "top-first", sources.fingerprint(settings()))
    train = loaded.train
    val = loaded.val
    assert [len(scene.levels) for scene in train] == [2] and len(val) == 1
    assert loaded.attrs["format_version"] == sources.FORMAT_VERSION
    lf = synthetic.generate_light_field(1000, synthetic.SyntheticConfig(height=64, width=64))
    alphas = refocus.refocus_schedule(*lf.disparity_range(), 2)
    np.testing.assert_allclose([level.alpha for level in train[0].levels], alphas)
    np.testing.assert_allclose(train[0].levels[1].label, lf.gt_disp - np.float32(alphas[1]), atol=1e-6)
    with pytest.raises(cache.CacheError, match=r"c\.h5: stale cache"):
        cache.load_cache(small_cache, "top-first", sources.fingerprint(settings(refocus=3)))


def test_truncated_and_foreign_cache(small_cache, tmp_path, settings):
    truncated = tmp_path / "trunc.h5"
    truncated.write_bytes(small_cache.read_bytes()[:5000])
    with pytest.raises(cache.CacheError, match=r"trunc\.h5: truncated or corrupt"):
        cache.load_cache(truncated, "top-first")
    with pytest.raises(cache.CacheError, match=r"trunc\.h5: truncated or corrupt"):
        cache.ensure_cache(truncated, settings())
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = 1
    with pytest.raises(cache.CacheError, match=r"foreign\.h5: not an EPI-ORM patch cache"):
        cache.load_cache(foreign, "top-first")


def test_no_training_data_is_an_error(tmp_path, settings):
    with pytest.raises(cache.CacheError, match="no training data"):
        cache.build_cache(tmp_path / "x.h5", settings(synthetic=0))


