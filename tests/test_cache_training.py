import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from epi_orm_keras import cache, refocus, synthetic

ROOT = Path(__file__).resolve().parents[1]
SMALL = (64, 64)


def _settings(**kw):
    base = dict(data_dir=None, refocus=2, synthetic=1, synthetic_size=SMALL, texture_scenes=())
    base.update(kw)
    return cache.CacheSettings(**base)


@pytest.fixture(scope="module")
def small_cache(tmp_path_factory):
    path = tmp_path_factory.mktemp("cache") / "c.h5"
    cache.build_cache(path, _settings(), log=lambda *a: None)
    return path


def test_fingerprint_changes_with_settings():
    base = cache.fingerprint(_settings())
    assert cache.fingerprint(_settings()) == base
    for change in (dict(refocus=3), dict(synthetic=2), dict(synthetic_seed=5),
                   dict(patch_width=31, n_views=9), dict(texture_scenes=("greek",))):
        assert cache.fingerprint(_settings(**change)) != base, change


def test_fingerprint_covers_real_files(data_dir):
    s = _settings(data_dir=str(data_dir), synthetic=0)
    with pytest.warns(UserWarning, match="training scenes without GT or not found"):
        assert cache.fingerprint(s) != cache.fingerprint(_settings(synthetic=0))


def test_cache_contents_and_stale_detection(small_cache):
    train, val, attrs = cache.load_cache(small_cache, cache.fingerprint(_settings()))
    assert [len(levels) for levels in train] == [2] and len(val) == 1
    lf = synthetic.generate_light_field(1000, synthetic.SyntheticConfig(height=64, width=64))
    alphas = refocus.refocus_schedule(*lf.disparity_range(), 2)
    np.testing.assert_allclose([s.alpha for s in train[0]], alphas)
    np.testing.assert_allclose(train[0][1].label, lf.gt_disp - np.float32(alphas[1]), atol=1e-6)
    with pytest.raises(cache.CacheError, match=r"c\.h5: stale cache"):
        cache.load_cache(small_cache, cache.fingerprint(_settings(refocus=3)))


def test_truncated_and_foreign_cache(small_cache, tmp_path):
    truncated = tmp_path / "trunc.h5"
    truncated.write_bytes(small_cache.read_bytes()[:5000])
    with pytest.raises(cache.CacheError, match=r"trunc\.h5: truncated or corrupt"):
        cache.load_cache(truncated)
    with pytest.raises(cache.CacheError, match=r"trunc\.h5: truncated or corrupt"):
        cache.ensure_cache(truncated, _settings())
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = 1
    with pytest.raises(cache.CacheError, match=r"foreign\.h5: not an EPI-ORM patch cache"):
        cache.load_cache(foreign)


def test_sampled_patches_equal_refocused_slices(small_cache):
    train, _, _ = cache.load_cache(small_cache)
    lf = synthetic.generate_light_field(1000, synthetic.SyntheticConfig(height=64, width=64))
    alphas = [s.alpha for s in train[0]]
    sampler = cache.PatchSampler(train, np.random.default_rng(5))
    px, py, labels = sampler.sample(32)
    _, level_ids, ys, xs = cache.PatchSampler(train, np.random.default_rng(5)).draw(32)
    assert ys.min() >= 14 and ys.max() < 50 and xs.min() >= 14 and xs.max() < 50
    assert set(level_ids.tolist()) == {0, 1}
    for i in range(32):
        shifted = refocus.refocus_light_field(lf, alphas[level_ids[i]])
        rows = np.clip(np.rint(shifted.row_stack()), 0, 255).astype(np.uint8)
        cols = np.clip(np.rint(shifted.col_stack()), 0, 255).astype(np.uint8)
        y, x = ys[i], xs[i]
        scale = np.float32(1 / 255)      # the original's np.float32((1/255) * patch)
        np.testing.assert_array_equal(px[i], rows[:, y, x - 14:x + 15].astype(np.float32) * scale)
        np.testing.assert_array_equal(py[i], cols[:, y - 14:y + 15, x].astype(np.float32) * scale)
        assert labels[i, 0, 0, 0] == pytest.approx(lf.gt_disp[y, x] - alphas[level_ids[i]], abs=1e-6)


def test_sampler_is_seeded(small_cache):
    train, _, _ = cache.load_cache(small_cache)
    a = cache.PatchSampler(train, np.random.default_rng(1)).sample(16)
    b = cache.PatchSampler(train, np.random.default_rng(1)).sample(16)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[2], b[2])


def test_no_training_data_is_an_error(tmp_path):
    with pytest.raises(cache.CacheError, match="no training data"):
        cache.build_cache(tmp_path / "x.h5", _settings(synthetic=0))


def test_validation_on_test_scene_refused(tmp_path, data_dir):
    with pytest.raises(cache.CacheError, match="'cotton' is a reported test scene"), \
            pytest.warns(UserWarning, match="training scenes without GT or not found"):
        cache.build_cache(tmp_path / "x.h5", _settings(data_dir=str(data_dir), synthetic=0,
                                                       refocus=0, val_scenes=("cotton",)),
                          log=lambda *a: None)


# --------------------------------------------------------------- training

def test_small_model_learns_on_synthetic(tmp_path):
    import keras

    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.model import build_model
    from epi_orm_keras.training import TrainConfig, train, validate, validation_pixels

    model_cfg = ModelConfig(filters=16)
    cfg = TrainConfig(run_dir=str(tmp_path / "run"), data_dir=None, epochs=2, steps_per_epoch=100,
                      batch_size=64, lr=1e-3, refocus=0, synthetic=3, synthetic_size=(96, 96),
                      val_pixels=0, checkpoint_every=1000, bn_batches=3, model=model_cfg.to_dict())
    result = train(cfg, log=lambda *a: None)
    # The untrained model of the same seed, on the same validation pixels.
    keras.utils.set_random_seed(cfg.seed)
    initial = build_model(model_cfg)
    _, val, _ = cache.load_cache(tmp_path / "run" / "cache.h5")
    picks = validation_pixels(val, 0, 15, cfg.seed)
    before = validate(initial, picks)["mae"]
    after = result["rows"][-1]["val_mae"]
    assert after <= 0.7 * before, (before, after)
    run = tmp_path / "run"
    for name in ("best.weights.h5", "last.weights.h5", "config.json", "log.csv", "progress.png"):
        assert (run / name).is_file(), name
    saved = json.loads((run / "config.json").read_text())
    assert saved["lr"] == 1e-3 and saved["model"]["filters"] == 16


def _train_cmd(run_dir, *extra):
    return [sys.executable, str(ROOT / "train.py"), "--run-dir", str(run_dir), "--filters", "4",
            "--synthetic", "1", "--synthetic-size", "64", "64", "--refocus", "2",
            "--steps", "60", "--steps-per-epoch", "20", "--checkpoint-every", "5",
            "--val-pixels", "200", "--batch-size", "16", "--bn-batches", "2", *extra]


def _env():
    return dict(os.environ, KERAS_BACKEND="tensorflow", TF_CPP_MIN_LOG_LEVEL="2",
                PYTHONPATH=str(ROOT))


def test_sigkill_and_resume_keeps_step_count(tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen(_train_cmd(run), env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    try:
        # Kill mid-epoch 2, after at least one mid-epoch checkpoint beyond step 20.
        while time.time() < deadline:
            steps = [int(p.name.split("-")[1]) for p in run.glob("ckpt-*") if (p / "state.json").exists()]
            if steps and max(steps) > 25:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    killed_at = max(int(p.name.split("-")[1]) for p in run.glob("ckpt-*"))
    assert 25 < killed_at < 60
    done = subprocess.run(_train_cmd(run, "--resume"), env=_env(), capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"resuming from ckpt-{killed_at:09d}" in done.stdout
    with open(run / "log.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3]
    assert [int(r["step"]) for r in rows] == [20, 40, 60]
    final = max(run.glob("ckpt-*"))
    assert json.loads((final / "state.json").read_text())["step"] == 60


def test_distribute_matches_single_device(tmp_path):
    """Two replicas (a subprocess: the CPU is split before TensorFlow starts)
    against one (train.py's main in this process), same arguments."""
    import train as train_cli

    losses = {}
    for name, extra in (("one", ()), ("two", ("--distribute", "--cpu-devices", "2"))):
        run = tmp_path / name
        cmd = _train_cmd(run, *extra)
        cmd[cmd.index("--steps") + 1] = "10"
        cmd[cmd.index("--steps-per-epoch") + 1] = "10"
        if extra:
            proc = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300)
            assert proc.returncode == 0, proc.stderr[-3000:]
            assert "distribute: MirroredStrategy over 2 devices" in proc.stdout, proc.stdout[-2000:]
        else:
            from epi_orm_keras import io

            # train.py warns that the data folder lacks most of the 16 training scenes.
            expected = (pytest.warns(UserWarning, match="training scenes without GT")
                        if io.default_data_dir() else contextlib.nullcontext())
            with expected:
                assert train_cli.main(cmd[2:]) == 0
        with open(run / "log.csv") as handle:
            losses[name] = float(next(csv.DictReader(handle))["loss"])
    assert losses["two"] == pytest.approx(losses["one"], rel=0.05), losses


def test_ctrl_c_stops_with_checkpoint(tmp_path):
    run = tmp_path / "run"
    cmd = _train_cmd(run)
    cmd[cmd.index("--checkpoint-every") + 1] = "1000"   # only the interrupt writes one mid-epoch
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    deadline = time.time() + 240
    while time.time() < deadline and not list(run.glob("ckpt-000000020")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, out[-2000:]
    assert "interrupted at step" in out
    steps = sorted(int(p.name.split("-")[1]) for p in run.glob("ckpt-*"))
    assert steps and 20 <= steps[-1] < 60
    state = json.loads((run / f"ckpt-{steps[-1]:09d}" / "state.json").read_text())
    assert state["step"] == steps[-1] and (run / "last.weights.h5").is_file()


def test_resume_with_new_learning_rate(tmp_path):
    """--resume --lr: the new rate applies from the resumed step, the log
    records both, and a plain --resume keeps the run's rate."""
    import keras

    import train as train_cli
    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.training import TrainConfig, train

    common = dict(run_dir=str(tmp_path / "run"), data_dir=None, steps_per_epoch=5, batch_size=8,
                  refocus=0, synthetic=1, synthetic_size=SMALL, val_pixels=50, checkpoint_every=5,
                  bn_batches=2, model=ModelConfig(filters=4).to_dict())
    train(TrainConfig(total_steps=10, lr=1e-3, **common), log=lambda *x: None)
    train_sources, _, _ = cache.load_cache(tmp_path / "run" / "cache.h5")

    def stream_state(steps):
        """The data RNG state after ``steps`` batches of an uninterrupted run."""
        sampler = cache.PatchSampler(train_sources, np.random.default_rng(0))
        for _ in range(steps):
            sampler.draw(common["batch_size"])
        return sampler.rng.bit_generator.state

    def checkpoint_state():
        return json.loads(max((tmp_path / "run").glob("ckpt-*")).joinpath("state.json").read_text())

    assert checkpoint_state()["rng"] == stream_state(10)
    assert train_cli._saved_lr(tmp_path / "run", resume=True) == 1e-3
    assert train_cli._saved_lr(tmp_path / "run", resume=False) == 1e-4
    lines = []
    train(TrainConfig(total_steps=15, lr=2e-4, **common), resume=True, log=lines.append)
    assert "learning rate 0.001 -> 0.0002 from step 10" in lines
    # The resumed run continued the same batch stream: its state after 15 steps is
    # that of an uninterrupted run's.
    assert checkpoint_state()["step"] == 15 and checkpoint_state()["rng"] == stream_state(15)
    with open(tmp_path / "run" / "log.csv") as handle:
        lrs = [float(r["lr"]) for r in csv.DictReader(handle)]
    assert lrs == pytest.approx([1e-3, 1e-3, 2e-4], rel=1e-6)
    model = keras.saving.load_model(max((tmp_path / "run").glob("ckpt-*")) / "model.keras")
    assert float(keras.ops.convert_to_numpy(model.optimizer.learning_rate)) == pytest.approx(2e-4)
    # The saved statistics are the precise-BN average of epoch 3's own batches.
    from epi_orm_keras.model import batch_norm_layers
    from epi_orm_keras.training import precise_batch_norm

    bn = batch_norm_layers(model)
    saved = [keras.ops.convert_to_numpy(layer.moving_variance) for layer in bn]
    precise_batch_norm(model, train_sources, common["bn_batches"], common["batch_size"], (0, 3))
    for layer, before in zip(bn, saved):
        np.testing.assert_allclose(keras.ops.convert_to_numpy(layer.moving_variance), before,
                                   rtol=1e-5, err_msg=layer.name)
