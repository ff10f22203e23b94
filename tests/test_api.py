"""The package's public face: load, predict, presets, registration on import,
the confidence map and its sparsification, the submission zip, and the wheel
installed outside the repository."""

import json
import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from epi_orm_keras import formats, metrics, submission

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------- sparsification

def test_sparsification_against_hand_computed_figures():
    """Four scored pixels (no border): errors 0.01, 0.5, 0.02, 0.3 with
    confidences ranking them 0.5 first: the curve and the oracle's by hand."""
    gt = np.zeros((2, 2))
    disp = np.array([[0.01, 0.5], [0.02, 0.3]])
    confidence = np.array([[0.1, 0.9], [0.2, 0.8]])      # ranks 0.5, 0.3, 0.02, 0.01
    got = metrics.sparsification(disp, gt, confidence, border=0, steps=4)
    assert got["fractions"] == [0.25, 0.5, 0.75, 0.9, 1.0]
    # Shares 25/50/75/90/100 % keep 1, 2, 3, 4 (ceil 3.6), 4 pixels.
    assert got["badpix_0.07"] == pytest.approx([100, 100, 200 / 3, 50, 50])
    assert got["oracle_badpix_0.07"] == pytest.approx([0, 0, 100 / 3, 50, 50])
    sq = [0.25, 0.09, 0.0004, 0.0001]
    want = [100 * np.mean(sq[:n]) for n in (1, 2, 3, 4, 4)]
    assert got["mse_x100"] == pytest.approx(want)
    # AUSE over shares 1/4 .. 4/4: the mean gap of the curves at 1, 2, 3, 4 pixels.
    assert got["ause_badpix_0.07"] == pytest.approx(np.mean([100, 100, 100 / 3, 0]))
    oracle_sq = sorted(sq)
    gaps = [100 * (np.mean(sq[:n]) - np.mean(oracle_sq[:n])) for n in (1, 2, 3, 4)]
    assert got["ause_mse_x100"] == pytest.approx(np.mean(gaps))
    perfect = metrics.sparsification(disp, gt, -np.abs(disp), border=0)
    assert perfect["ause_badpix_0.07"] == pytest.approx(0) and perfect["ause_mse_x100"] == \
        pytest.approx(0)


def test_sparsification_refuses_mismatched_or_empty_maps():
    with pytest.raises(ValueError, match="shapes differ"):
        metrics.sparsification(np.zeros((4, 4)), np.zeros((4, 4)), np.zeros((4, 3)), border=0)
    with pytest.raises(ValueError, match="no pixel to rank"):
        metrics.sparsification(np.full((4, 4), np.nan), np.zeros((4, 4)), np.zeros((4, 4)),
                               border=0)


def test_confidence_is_one_where_copies_agree_and_half_at_the_threshold():
    from epi_orm_keras.inference import CONFIDENCE_SCALE, confidence

    preds = np.array([[0.2, 1.0, -0.5], [0.2, 1.07, 0.5], [0.2, 1.03, 0.0]], np.float32)
    np.testing.assert_allclose(confidence(preds.max(axis=0) - preds.min(axis=0)),
                               [1.0, 0.5, CONFIDENCE_SCALE / (CONFIDENCE_SCALE + 1.0)],
                               rtol=1e-5)


# ------------------------------------------------------------- submission

def _submission_folder(tmp_path, scenes, shape=(512, 512), runtime="12.5\n"):
    for scene in scenes:
        disp = np.random.default_rng(0).normal(size=shape).astype(np.float32)
        formats.write_pfm(tmp_path / "disp_maps" / f"{scene}.pfm", disp)
        formats.write_atomic(tmp_path / "runtimes" / f"{scene}.txt", runtime.encode())
    return tmp_path


def test_submission_zip_holds_exactly_the_scenes_and_names_the_rest(tmp_path):
    folder = _submission_folder(tmp_path / "eval", ["cotton"])
    (folder / "figures").mkdir()
    (folder / "metrics.json").write_text("{}")            # not part of a submission
    lacking = submission.write_submission(folder, ["cotton"], tmp_path / "s.zip")
    with zipfile.ZipFile(tmp_path / "s.zip") as archive:
        assert sorted(archive.namelist()) == ["disp_maps/cotton.pfm", "runtimes/cotton.txt"]
        assert archive.read("runtimes/cotton.txt") == b"12.5\n"
        archive.extractall(tmp_path / "back")
    np.testing.assert_array_equal(formats.read_pfm(tmp_path / "back/disp_maps/cotton.pfm"),
                                  formats.read_pfm(folder / "disp_maps/cotton.pfm"))
    assert len(lacking) == 11 and "cotton" not in lacking and "origami" in lacking


@pytest.mark.parametrize("case, message", [
    ("size", "a 64x64 float32 map; the benchmark takes 512x512"),
    ("nan", "1 pixels are not finite"),
    ("runtime", "'-3' is not a positive number of seconds"),
    ("scene", "'antinous' is not one the benchmark scores"),
    ("missing", "runtimes/cotton.txt: missing"),
])
def test_submission_check_refuses_what_the_benchmark_would(tmp_path, case, message):
    scene = "antinous" if case == "scene" else "cotton"
    folder = _submission_folder(tmp_path, [scene], shape=(64, 64) if case == "size" else
                                (512, 512), runtime="-3" if case == "runtime" else "1.0")
    if case == "nan":
        disp = formats.read_pfm(folder / "disp_maps/cotton.pfm")
        disp[3, 4] = np.nan
        formats.write_pfm(folder / "disp_maps/cotton.pfm", disp)
    if case == "missing":
        (folder / "runtimes/cotton.txt").unlink()
    with pytest.raises(submission.SubmissionError, match=re.escape(message)):
        submission.write_submission(folder, [scene], tmp_path / "s.zip")
    assert not (tmp_path / "s.zip").exists()


# ------------------------------------------------------------- load and presets

@pytest.mark.slow
def test_load_opens_each_kind_of_file(small_weights, tmp_path, data_dir):
    import keras

    import epi_orm_keras
    from epi_orm_keras.model import EPIORM
    from epi_orm_keras.presets import PresetError, read_metadata

    bundled = epi_orm_keras.load("epi_orm_hci")
    assert isinstance(bundled, EPIORM) and bundled.count_params() == 2_387_201
    assert bundled.model_config.input_y_order == "top-first"
    assert read_metadata("epi_orm_hci")["steps"] == 35000
    tiny = epi_orm_keras.load(small_weights)                       # a .keras file
    preset = tiny.save_to_preset(tmp_path / "tiny_preset", metadata={"note": "test"})
    assert sorted(p.name for p in preset.iterdir()) == ["config.json", "metadata.json",
                                                        "model.weights.h5"]
    assert json.loads((preset / "metadata.json").read_text())["note"] == "test"
    for again in (epi_orm_keras.load(preset), EPIORM.from_preset(str(preset))):
        for a, b in zip(tiny.get_weights(), again.get_weights()):
            np.testing.assert_array_equal(a, b)
        assert again.model_config == tiny.model_config
    with pytest.raises(FileExistsError, match="never written over"):
        tiny.save_to_preset(preset)
    reference = data_dir.parent / "keras2_reference" / "original_define_epi_3out.hdf5"
    if reference.is_file():
        keras2 = epi_orm_keras.load(reference)                     # the authors' layout
        assert keras2.model_config.input_y_order == "bottom-first"
    with pytest.raises(PresetError, match="no such preset"):
        EPIORM.from_preset("no_such_preset")
    from epi_orm_keras.weights import WeightsError

    (tmp_path / "empty").mkdir()
    with pytest.raises(WeightsError, match="not a preset folder"):
        epi_orm_keras.load(tmp_path / "empty")
    assert keras.backend.backend() == "tensorflow"


# ------------------------------------------------------------- predict

@pytest.mark.slow
def test_predict_confidence_ranks_pixels_on_a_synthetic_scene():
    """The bundled preset on a 24x24 synthetic scene with exact GT: with tta
    the most confident half has a lower BadPix 0.07 than all pixels; without,
    no confidence."""
    import epi_orm_keras
    from epi_orm_keras import synthetic

    lf = synthetic.generate_light_field(5, synthetic.SyntheticConfig(
        height=24, width=24, n_planes=3, min_size=8, max_size=18, disp_min=-1.5, disp_max=1.5))
    model = epi_orm_keras.load("epi_orm_hci")
    result = epi_orm_keras.predict(model, lf, tta=True, precision="fp32")
    assert result.precision == "fp32" and result.seconds > 0
    assert result.disparity.shape == result.confidence.shape == (24, 24)
    assert ((result.confidence > 0) & (result.confidence <= 1)).all()
    err = np.abs(result.disparity - lf.gt_disp)
    confident = result.confidence >= np.median(result.confidence)
    assert np.mean(err[confident] > 0.07) < np.mean(err > 0.07) - 0.05
    curve = metrics.sparsification(result.disparity, lf.gt_disp, result.confidence, border=0)
    assert curve["badpix_0.07"][0] < curve["badpix_0.07"][-1]
    single = epi_orm_keras.predict(model, lf, precision="fp32")
    assert single.confidence is None and np.isfinite(single.disparity).all()


@pytest.mark.slow
def test_wheel_outside_the_repository_evaluates_like_the_api(tmp_path, data_dir):
    """The wheel installed into a fresh environment (its dependencies seen from
    this one) evaluates a cropped cotton with `epi-orm-evaluate` and with
    `epi_orm_keras.predict`, to the same numbers, from outside the clone."""
    import sysconfig

    import shutil

    source = tmp_path / "source"                  # built from a copy: no build/ in the clone
    shutil.copytree(ROOT / "epi_orm_keras", source / "epi_orm_keras",
                    ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, source / name)
    wheels = tmp_path / "wheels"
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                           "--no-build-isolation", "-q", "-w", str(wheels), str(source)],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    wheel = next(wheels.glob("epi_orm_keras-*.whl"))
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
    assert "epi_orm_keras/presets/epi_orm_hci/model.weights.h5" in names
    assert not any(n.startswith(("tests/", "experiments/", "benchmarks/")) for n in names)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig."
                                "get_paths()['purelib'])"], capture_output=True, text=True,
                               check=True).stdout.strip())
    (site / "outer.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    proc = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install",
                           "--no-deps", "-q", str(wheel)], capture_output=True, text=True,
                          timeout=300)
    if proc.returncode != 0 and "no such option: --python" in proc.stderr:
        pytest.skip("pip too old for --python")
    assert proc.returncode == 0, proc.stderr[-2000:]
    scene = tmp_path / "cotton40"
    from test_evaluate import _cropped_copy

    _cropped_copy(data_dir / "training" / "cotton", scene, 40)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "EPI_ORM_DATA")}
    proc = subprocess.run([str(venv / "bin" / "epi-orm-evaluate"), "--lf-dir", str(scene),
                           "--precision", "fp32", "--no-progress", "--out", "out"],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "precision fp32 (as asked)" in proc.stdout
    script = ("import epi_orm_keras, numpy as np\n"
              f"r = epi_orm_keras.predict(epi_orm_keras.load('epi_orm_hci'), {str(scene)!r}, "
              "precision='fp32')\n"
              "np.save('api.npy', r.disparity)\n"
              "print(epi_orm_keras.__file__)\n")
    proc = subprocess.run([str(python), "-c", script], capture_output=True, text=True,
                          timeout=600, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert Path(proc.stdout.split()[-1]).is_relative_to(venv)       # not the clone's copy
    cli = formats.read_pfm(tmp_path / "out" / "disp_maps" / "cotton40.pfm")
    api = np.load(tmp_path / "api.npy")
    np.testing.assert_allclose(api, cli, atol=1e-6)
    assert cli.shape == (40, 40) and np.isfinite(cli).all() and np.unique(cli).size > 100


@pytest.mark.slow
def test_readme_python_example_runs_as_written(data_dir, tmp_path):
    """The README's first Python block, on a 16x16 crop of cotton in place of
    the full scene (the only change)."""
    from test_evaluate import _cropped_copy

    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("## Python"):]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    assert 'epi_orm_keras.predict(model, "hci_dataset/training/cotton", tta=True)' in code
    scene = tmp_path / "cotton16"
    _cropped_copy(data_dir / "training" / "cotton", scene, 16)
    code = code.replace("hci_dataset/training/cotton", str(scene))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=600, cwd=tmp_path,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode == 0, proc.stderr[-2000:]
    shape, conf_shape, *_ = proc.stdout.strip().splitlines()[-1].split(") ")
    assert shape == "(16, 16" and conf_shape == "(16, 16"
    assert proc.stdout.startswith("predict cotton16: 16x16 = 256 pixels x 8 symmetric copies")
    assert (tmp_path / "outputs" / "cotton" / "disp_maps_png" / "cotton16.png").is_file()


def test_predict_checks_its_views_and_batch_as_the_cli_does(small_weights):
    """Views that are not grey levels 0-255 and impossible batches are refused
    in one line before any prediction."""
    import dataclasses

    import epi_orm_keras
    from epi_orm_keras import errors, formats, memory, synthetic
    from epi_orm_keras.config import MAX_BATCH

    model = epi_orm_keras.load(small_weights)
    lf = synthetic.generate_light_field(3, synthetic.SyntheticConfig(height=32, width=32,
                                                                     min_size=8, max_size=16))

    def with_views(change):
        return dataclasses.replace(lf, views={k: change(v) for k, v in lf.views.items()})

    cases = [(lambda v: v.astype(np.float32) / 255, r"float views in \[0, 1\].*multiply them "
                                                    r"by 255"),
             (lambda v: np.where(v > 100, np.nan, v.astype(np.float32)), "NaN or inf"),
             (lambda v: v.astype(np.uint16) * 257, "is uint16.*divide by 257"),
             (lambda v: v.astype(np.float32) * 2, r"spans \d+ to \d+; views are grey levels"),
             (lambda v: v[..., 0], r"has shape \(32, 32\); views are \(H, W, 3\)")]
    for change, message in cases:
        with pytest.raises(formats.LightFieldError, match=message):
            epi_orm_keras.predict(model, with_views(change), precision="fp32")
    with pytest.raises(ValueError, match=f"from 1 to {MAX_BATCH:,}"):
        epi_orm_keras.predict(model, lf, batch_size=10**9, precision="fp32")
    per_pixel = memory.INFERENCE_BYTES_PER_PIXEL * model.model_config.filters / 128
    if MAX_BATCH * per_pixel > (memory.available_memory() or 0):
        with pytest.raises(errors.RuntimeSettingError, match="batch_size"):
            epi_orm_keras.predict(model, lf, batch_size=MAX_BATCH, precision="fp32")
    as_float = epi_orm_keras.predict(model, with_views(lambda v: v.astype(np.float32)),
                                     precision="fp32")
    as_uint8 = epi_orm_keras.predict(model, lf, precision="fp32")
    np.testing.assert_array_equal(as_float.disparity, as_uint8.disparity)


def test_prediction_saves_every_format_and_they_read_back(small_weights, tmp_path):
    import imageio.v3 as iio

    import epi_orm_keras
    from epi_orm_keras import synthetic

    model = epi_orm_keras.load(small_weights)
    lf = synthetic.generate_light_field(5, synthetic.SyntheticConfig(height=32, width=40,
                                                                     min_size=8, max_size=16))
    result = epi_orm_keras.predict(model, lf, tta=True, precision="fp32")
    files = result.save(tmp_path, formats=("pfm", "png", "png16", "npy"))
    names = sorted(str(p.relative_to(tmp_path)) for p in files)
    assert names == sorted(f"{folder}/{lf.name}{suffix}"
                           for base in ("disp_maps", "confidence")
                           for folder, suffix in ((base, ".pfm"), (f"{base}_png", ".png"),
                                                  (f"{base}_png16", ".png"),
                                                  (f"{base}_npy", ".npy")))
    np.testing.assert_array_equal(epi_orm_keras.read_pfm(tmp_path / "disp_maps" / f"{lf.name}.pfm"),
                                  result.disparity)
    np.testing.assert_array_equal(np.load(tmp_path / "disp_maps_npy" / f"{lf.name}.npy"),
                                  result.disparity)
    mapping = json.loads((tmp_path / "disp_maps_png16" / f"{lf.name}.json").read_text())
    lo, hi = mapping["lo"], mapping["hi"]
    assert (lo, hi) == result.disparity_range          # the scene's range
    inside = (result.disparity >= lo) & (result.disparity <= hi)
    back = epi_orm_keras.read_png16(tmp_path / "disp_maps_png16" / f"{lf.name}.png")
    assert np.abs(back - result.disparity)[inside].max() <= (hi - lo) / 65535 / 2 + 1e-6
    colour = iio.imread(tmp_path / "disp_maps_png" / f"{lf.name}.png")
    assert colour.shape == (32, 40, 3) and colour.dtype == np.uint8
    with pytest.raises(ValueError, match="unknown map format"):
        result.save(tmp_path, formats=("exr",))


@pytest.mark.slow
def test_predict_folds_a_model_once_and_again_after_its_weights_change(small_weights,
                                                                        synthetic_small,
                                                                        monkeypatch):
    import epi_orm_keras
    from epi_orm_keras import prediction

    model = epi_orm_keras.load(small_weights)
    calls = []
    fold = prediction.inference_model
    monkeypatch.setattr(prediction, "inference_model",
                        lambda m, **kw: calls.append(kw) or fold(m, **kw))
    crop = synthetic_small
    first = epi_orm_keras.predict(model, crop, precision="fp32", progress=False)
    again = epi_orm_keras.predict(model, crop, precision="fp32", progress=False)
    assert len(calls) == 1 and np.array_equal(first.disparity, again.disparity, equal_nan=True)
    head = model.get_layer("loss_output")
    head.set_weights([head.get_weights()[0] * 2, head.get_weights()[1]])
    changed = epi_orm_keras.predict(model, crop, precision="fp32", progress=False)
    assert len(calls) == 2
    assert not np.allclose(changed.disparity, first.disparity, equal_nan=True)


@pytest.mark.slow
def test_import_order_does_not_change_what_the_package_prints(small_weights, tmp_path):
    """Keras first: after the lines Keras' own import prints, loading and
    predicting print nothing, as they print nothing with the package first.
    Importing the package starts no Keras, and keras.saving.load_model opens
    this project's .keras files either way."""
    use = ("import sys\nsys.stderr.write('MARK\\n')\nimport epi_orm_keras\n"
           "from epi_orm_keras import synthetic\n"
           f"model = epi_orm_keras.load({str(small_weights)!r})\n"
           "scene = synthetic.generate_light_field(1, synthetic.SyntheticConfig(height=40, width=40))\n"
           "epi_orm_keras.predict(model, scene, progress=False)\n"
           f"m = keras.saving.load_model({str(small_weights)!r})\n"
           "print(type(m).__name__, m.model_config.filters)\n")
    env = {k: v for k, v in os.environ.items() if k not in ("TF_CPP_MIN_LOG_LEVEL",)}
    env.update(KERAS_BACKEND="tensorflow", PYTHONPATH=str(ROOT))
    for first in ("import keras\n",
                  "import sys, epi_orm_keras\nassert 'keras' not in sys.modules\nimport keras\n"):
        done = subprocess.run([sys.executable, "-c", first + use], capture_output=True,
                              text=True, cwd=tmp_path, env=env, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        assert done.stderr.split("MARK\n", 1)[1] == "", (first, done.stderr)
        assert done.stdout.split()[-2:] == ["EPIORM", "4"], done.stdout
