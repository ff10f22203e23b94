import json
import shutil
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from epi_orm_keras import epi, io
from epi_orm_keras.config import ModelConfig

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def small_weights(tmp_path_factory):
    """A tiny EPI-ORM (4 filters) with random weights, saved with its config sidecar."""
    import keras

    from epi_orm_keras.model import build_model
    from epi_orm_keras.weights import save_config

    folder = tmp_path_factory.mktemp("weights")
    keras.utils.set_random_seed(3)
    cfg = ModelConfig(filters=4)
    model = build_model(cfg)
    head = model.get_layer("loss_output")
    head.set_weights([head.get_weights()[0] * 20, head.get_weights()[1]])
    path = folder / "tiny.weights.h5"
    model.save_weights(path)
    save_config(cfg, path)
    return path


def test_prediction_equals_direct_patches(small_weights, synthetic_small, tmp_path):
    from epi_orm_keras import evaluation
    from epi_orm_keras.weights import load_model_file

    model, cfg, _ = load_model_file(small_weights)
    assert cfg == ModelConfig(filters=4)
    result = evaluation.evaluate_light_field(model, synthetic_small, tmp_path, batch_size=256,
                                             progress=False)
    disp = result["disparity"]
    assert disp.shape == (96, 128) and np.isfinite(disp).all()
    stacks = epi.stacks_from_light_field(synthetic_small)
    ys = np.array([0, 0, 95, 50, 13, 95])
    xs = np.array([0, 127, 0, 64, 2, 127])
    px, py = epi.cut_patch_pairs(stacks, ys, xs)
    direct = model.predict([px, py], verbose=0).reshape(-1)
    np.testing.assert_allclose(disp[ys, xs], direct, atol=1e-5)
    assert len(np.unique(disp)) > 1000  # pixel-dependent, not a constant
    back = io.read_pfm(tmp_path / "disp_maps" / f"{synthetic_small.name}.pfm")
    np.testing.assert_array_equal(back, disp)
    assert float((tmp_path / "runtimes" / f"{synthetic_small.name}.txt").read_text()) > 0


@pytest.mark.parametrize("fold", [True, False])
def test_bf16_inference_model_keeps_weights(small_weights, synthetic_small, fold):
    import keras

    from epi_orm_keras import evaluation
    from epi_orm_keras.weights import load_model_file

    model, _, _ = load_model_file(small_weights)
    keras.mixed_precision.set_dtype_policy("mixed_bfloat16")
    try:
        fast = evaluation.inference_model(model, fold=fold)
    finally:
        keras.mixed_precision.set_dtype_policy("float32")
    bn = [layer.name for layer in fast.layers if isinstance(layer, keras.layers.BatchNormalization)]
    assert bn == (["S3_BN_last_3"] if fold else [
        layer.name for layer in model.layers if isinstance(layer, keras.layers.BatchNormalization)])
    assert len(bn) == (1 if fold else 27)
    stacks = epi.stacks_from_light_field(synthetic_small)
    px, py = epi.cut_patch_pairs(stacks, np.arange(40, 60), np.arange(50, 70))
    a = model.predict([px, py], verbose=0)
    b = fast.predict([px, py], verbose=0)
    assert fast.get_layer("S3_c21").compute_dtype == "bfloat16"
    np.testing.assert_allclose(a, b, atol=0.05 * np.abs(a).max() + 1e-3)


def test_predict_batches_pads_the_last_batch(small_weights, synthetic_small):
    from epi_orm_keras import evaluation
    from epi_orm_keras.weights import load_model_file

    model, _, _ = load_model_file(small_weights)
    stacks = epi.stacks_from_light_field(synthetic_small)
    ys, xs = np.arange(7, 30), np.arange(11, 34)          # 23 pixels: batches 8, 8, 7
    px, py = epi.cut_patch_pairs(stacks, ys, xs)
    got = evaluation.predict_batches(model, px, py, batch_size=8)
    want = model.predict([px, py], verbose=0).reshape(-1)
    assert got.shape == (23,) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_cli_batch_default_is_the_library_default():
    import evaluate as evaluate_cli

    from epi_orm_keras import evaluation

    assert evaluate_cli.parse_args([]).batch_size == evaluation.DEFAULT_BATCH == 512


def _run(*args):
    return subprocess.run([sys.executable, str(ROOT / "evaluate.py"), *args], capture_output=True,
                          text=True, timeout=600, cwd=ROOT)


def test_cli_end_to_end_on_cotton(small_weights, data_dir, tmp_path):
    out = tmp_path / "out"
    proc = _run("--scene", "cotton", "--data-dir", str(data_dir), "--weights", str(small_weights),
                "--out", str(out), "--batch-size", "2048", "--no-progress")
    assert proc.returncode == 0, proc.stderr[-3000:]
    disp = io.read_pfm(out / "disp_maps" / "cotton.pfm")
    assert disp.shape == (512, 512) and np.isfinite(disp).all()
    assert float((out / "runtimes" / "cotton.txt").read_text()) > 0
    assert iio.imread(out / "figures" / "cotton_disp.png").shape == (512, 512, 3)
    assert iio.imread(out / "figures" / "cotton_badpix007.png").shape == (512, 512, 3)
    summary = json.loads((out / "metrics.json").read_text())
    scene = summary["scenes"][0]
    from epi_orm_keras import metrics

    gt = io.read_pfm(data_dir / "training" / "cotton" / "gt_disp_lowres.pfm")
    assert scene["metrics"]["badpix_0.07"] == pytest.approx(metrics.badpix(disp, gt, 0.07))
    assert scene["metrics"]["mse_x100"] == pytest.approx(metrics.mse100(disp, gt))
    assert set(scene["masks"]) == {"discontinuities", "planes", "smooth_surfaces"}
    assert "cotton" in proc.stdout and "0.869" in proc.stdout  # the paper's number beside ours


def test_cli_errors(small_weights, data_dir, tmp_path):
    proc = _run("--scene", "boxes", "--data-dir", str(data_dir), "--weights", str(small_weights),
                "--out", str(tmp_path / "o"))
    assert proc.returncode != 0 and "unknown scene 'boxes'" in proc.stderr and "cotton" in proc.stderr
    broken = tmp_path / "broken"
    shutil.copytree(data_dir / "training" / "dino", broken)
    (broken / "input_Cam040.png").unlink()
    proc = _run("--lf-dir", str(broken), "--weights", str(small_weights), "--out", str(tmp_path / "o"))
    assert proc.returncode != 0 and "missing 1 view(s): input_Cam040.png" in proc.stderr
    wrong = tmp_path / "wrong.weights.h5"
    shutil.copy(small_weights, wrong)   # no sidecar: default 128-filter architecture
    proc = _run("--scene", "cotton", "--data-dir", str(data_dir), "--weights", str(wrong),
                "--out", str(tmp_path / "o"))
    assert proc.returncode != 0 and "wrong.weights.h5: weights do not fit" in proc.stderr


def test_cli_without_dataset_runs_synthetic(small_weights, tmp_path):
    import os

    env = {k: v for k, v in os.environ.items() if k != io.DATA_ENV}
    proc = subprocess.run([sys.executable, str(ROOT / "evaluate.py"), "--weights",
                           str(small_weights), "--out", str(tmp_path / "o"), "--no-progress",
                           "--data-dir", str(tmp_path / "nowhere")],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "synthetic scene" in proc.stdout
    summary = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert summary["scenes"][0]["scene"] == "synthetic_0"
    assert summary["scenes"][0]["metrics"]["pixels"] == 482 * 482
