"""Bad input is refused before work starts, and no run or output is lost.

One block per kind of failure: run folders, the patch cache, CLI flags and
paths, view images, decoding errors, and start-up noise.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import imageio.v3 as iio
import numpy as np
import pytest

from epi_orm_keras import cache, formats, lightfield, sources

# ------------------------------------------------------------ flags

def test_train_cli_checks_flags_and_paths(tmp_path, capsys):
    from epi_orm_keras.commands import train as train_cli

    def run(*args):
        try:
            code = train_cli.main(list(args))
        except SystemExit as exc:
            code = exc.code
        return code, capsys.readouterr().err

    for flag, value, text in (("--batch-size", "0", "--batch-size must be >= 1, got 0"),
                              ("--steps-per-epoch", "-5", "--steps-per-epoch must be >= 1, got -5"),
                              ("--lr", "0", "--lr must be > 0, got 0.0"),
                              ("--synthetic", "-1", "--synthetic must be >= 0, got -1")):
        code, err = run("--run-dir", str(tmp_path / "r"), flag, value)
        assert code == 2 and text in err, err
    code, err = run("--run-dir", str(tmp_path / "r"), "--data-dir", str(tmp_path / "typo"))
    assert code == 2 and f"--data-dir {tmp_path / 'typo'}: dataset folder not found" in err
    blocker = tmp_path / "file"
    blocker.write_text("")
    code, err = run("--run-dir", str(blocker))
    assert code == 2 and f"--run-dir {blocker}: exists and is not a folder" in err
    code, err = run("--run-dir", str(tmp_path / "r"), "--resume", "--overwrite")
    assert code == 2 and "--resume and --overwrite exclude each other" in err


# ------------------------------------------------------------------ cache

def test_damaged_cache_is_refused(tmp_path, tiny_data):
    settings = tiny_data(refocus=2)
    path = tmp_path / "c.h5"
    cache.build_cache(path, settings, log=lambda *a: None)
    with h5py.File(path, "r") as f:
        rows = f["train/synthetic_1000/01/rows"]
        assert rows.fletcher32 and rows.chunks
        offset = rows.id.get_chunk_info(0).byte_offset
    cache.load_cache(path, "top-first", sources.fingerprint(settings))       # intact: loads
    for where in (offset + 100, path.stat().st_size // 2):
        damaged = tmp_path / f"damaged{where}.h5"
        raw = bytearray(path.read_bytes())
        raw[where:where + 16] = bytes(255 - b for b in raw[where:where + 16])
        damaged.write_bytes(bytes(raw))
        with pytest.raises(cache.CacheError, match=rf"damaged{where}\.h5: .*delete it to rebuild"):
            cache.load_cache(damaged, "top-first")
    with h5py.File(tmp_path / "old.h5", "w") as f:                # a cache without checksums
        f.attrs["fingerprint"] = "x"
        f.attrs["format_version"] = sources.FORMAT_VERSION
        f.attrs["settings"] = json.dumps({"patch_width": 29})
        f.create_dataset("train/s/00/rows", data=np.zeros((4, 9, 4, 3), np.uint8))
        f["train/s"].attrs["kind"] = "gt"
        f["train/s/00"].attrs["alpha"] = 0.0
    with pytest.raises(cache.CacheError, match=r"carries no checksum.*delete the cache"):
        cache.load_cache(tmp_path / "old.h5", "top-first")
    with h5py.File(tmp_path / "old.h5", "a") as f:                # an earlier format
        f.attrs["format_version"] = 2
    with pytest.raises(cache.CacheError, match=r"old\.h5: written by another version of this "
                                               r"project \(format 2, this one reads 3\)"):
        cache.load_cache(tmp_path / "old.h5", "top-first")


# ----------------------------------------------------------------- images

def _tiny_scene(folder, size=40):
    """17 random cross views of ``size`` x ``size`` in the HCI layout."""
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True)
    for row, col in dict.fromkeys(lightfield.cross_views()):
        iio.imwrite(folder / f"input_Cam{9 * row + col:03d}.png",
                    rng.integers(0, 256, (size, size, 3), dtype=np.uint8))
    return folder


def test_grayscale_or_grey_alpha_view_refused(tmp_path):
    scene = _tiny_scene(tmp_path / "s")
    assert lightfield.read_light_field(scene).centre.shape == (40, 40, 3)
    iio.imwrite(scene / "input_Cam013.png", np.zeros((40, 40), np.uint8))
    with pytest.raises(formats.LightFieldError, match=r"input_Cam013\.png: a grayscale image "
                                                 r"\(1 channel, shape \(40, 40\)\); EPI-ORM needs RGB"):
        lightfield.read_light_field(scene)
    iio.imwrite(scene / "input_Cam013.png", np.zeros((40, 40, 2), np.uint8))
    with pytest.raises(formats.LightFieldError, match=r"grayscale \+ alpha image \(2 channels"):
        lightfield.read_light_field(scene)


def test_decoding_errors_name_the_file(tmp_path):
    cfg = tmp_path / "parameters.cfg"
    cfg.write_bytes(bytes(range(128, 256)) * 4)
    with pytest.raises(formats.LightFieldError, match=r"parameters\.cfg: not a text file \(byte 0"):
        formats.read_parameters(cfg)
    cfg.write_text("[meta]\ndisp_min = 50%\n")      # '%' is text, not interpolation
    with pytest.raises(formats.LightFieldError, match=r"disp_min = '50%' is not a valid float"):
        formats.read_parameters(cfg)
    scene = _tiny_scene(tmp_path / "s")
    (scene / "mask_planes_lowres.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(formats.LightFieldError, match=r"mask_planes_lowres\.png: cannot read mask"):
        lightfield.read_light_field(scene)


# ----------------------------------------------------------------- noise

def test_start_up_noise_is_filtered_and_the_rest_kept(capfd):
    from epi_orm_keras import backends

    with backends._filtered_stderr():
        os.write(2, b"WARNING: All log messages before absl::InitializeLog() is called are "
                    b"written to STDERR\n")
        os.write(2, b"E0000 00:00:1.0 1 cuda_platform.cc:57] failed call to cuInit: INTERNAL\n"
                    b"=== Source Location Trace: === \n"
                    b"external/xla/xla/stream_executor/cuda/cuda_status.cc:50\n\n")
        os.write(2, b"I0000 port.cc:153] oneDNN custom operations are on. You may see\n")
        os.write(2, b"a real problem\n")
    err = capfd.readouterr().err
    assert err == "a real problem\n"


@pytest.mark.slow
def test_cli_start_is_quiet(tmp_path):
    """No CUDA probe or oneDNN lines on a plain start of the evaluate CLI."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    env = {k: v for k, v in os.environ.items() if k != "TF_CPP_MIN_LOG_LEVEL"}
    bad = tmp_path / "bad.keras"
    bad.write_text("not a zip")
    proc = subprocess.run([sys.executable, str(root / "evaluate.py"), "--weights", str(bad),
                           "--synthetic"], capture_output=True, text=True,
                          timeout=300, env=env, cwd=tmp_path)
    assert proc.returncode == 2
    assert "precision" in proc.stdout                 # Keras started before the load failed
    assert proc.stderr.strip() == (f"error: {bad}: not a complete .keras file (a .keras file is "
                                   "a zip archive; this one is truncated or damaged)")


@pytest.mark.slow
def test_a_torch_run_saving_a_model_is_quiet(tmp_path):
    """Under PyTorch, Keras' model.save imports TensorFlow; its start-up lines
    are filtered there too."""
    import importlib.util
    import subprocess
    import sys

    if importlib.util.find_spec("torch") is None:
        pytest.skip("torch is not installed")
    env = {k: v for k, v in os.environ.items() if k not in ("TF_CPP_MIN_LOG_LEVEL",
                                                            "KERAS_BACKEND")}
    code = ("import sys; from epi_orm_keras import backends; backends.select_backend('torch'); "
            "from epi_orm_keras.config import ModelConfig; "
            "from epi_orm_keras.model import build_model; "
            "build_model(ModelConfig(filters=2)).save(sys.argv[1]); print('saved')")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / "m.keras")],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0 and proc.stdout == "saved\n", proc.stderr[-2000:]
    assert proc.stderr == ""


# ------------------------------------------------------------ scene metadata

@pytest.mark.parametrize("edit, message", [
    (("disp_min", "nan"), "disp_min = nan is not a finite number"),
    (("disp_max", "-9"), r"disp_min = -\S+ must be below disp_max = -9.0"),
    (("image_resolution_x_px", "0"), "image_resolution_x_px = 0 must be positive"),
])
def test_bad_scene_parameters_are_refused_naming_the_scene(data_dir, tmp_path, tiny_data,
                                                           edit, message):
    """parameters.cfg read by the one reader: the cache (before the build),
    and evaluate.py (before predicting), each one line naming the file."""
    import re

    from epi_orm_keras.commands import evaluate

    scene = tmp_path / "additional" / "antinous"
    shutil.copytree(data_dir / "additional" / "antinous", scene)
    cfg = scene / "parameters.cfg"
    key, value = edit
    cfg.write_text(re.sub(rf"^{key} = .*$", f"{key} = {value}", cfg.read_text(), flags=re.M))
    with pytest.raises(formats.LightFieldError, match=rf"parameters.cfg: {message}"):
        formats.read_parameters(cfg)
    with pytest.raises(cache.CacheError, match=rf"antinous/parameters.cfg: {message}"):
        sources.training_scenes(tiny_data(data_dir=str(tmp_path)))
    assert evaluate.main(["--lf-dir", str(scene), "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o" / "disp_maps").exists()


def test_evaluate_refuses_a_capture_named_like_the_synthetic_scene(tmp_path, data_dir, capsys):
    from epi_orm_keras.commands import evaluate

    folder = tmp_path / "synthetic_0"
    shutil.copytree(data_dir / "additional" / "greek", folder)
    code = evaluate.main(["--synthetic", "--lf-dir", str(folder), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "two scenes named 'synthetic_0'" in err and "--synthetic" in err
    assert not (tmp_path / "o" / "disp_maps").exists()


# ----------------------------------------------------------------- precision

def test_precision_auto_follows_the_matrix_units(monkeypatch):
    from epi_orm_keras import backends, errors, plan

    backends.select_backend(None)
    monkeypatch.setattr(plan, "_gpu_bf16", lambda: None)
    monkeypatch.setattr(plan, "_cpu_flags", lambda: {"avx2", "amx_bf16", "amx_tile"})
    assert plan.resolve_precision("auto") == (
        "bf16", "auto: the CPU has bf16 matrix units (amx_bf16)")
    monkeypatch.setattr(plan, "_cpu_flags", lambda: {"avx2", "avx512f"})
    precision, reason = plan.resolve_precision("auto")
    assert precision == "fp32" and "no bf16 matrix units" in reason
    monkeypatch.setattr(plan, "_gpu_bf16", lambda: "NVIDIA H100")
    assert plan.resolve_precision("auto")[0] == "bf16"
    assert plan.resolve_precision("fp32") == ("fp32", "as asked")
    with pytest.raises(errors.RuntimeSettingError, match="auto is resolved first"):
        plan.dtype_policy_name("auto")


def test_train_py_precision_auto_is_printed_and_recorded(tmp_path, capsys, monkeypatch):
    """train.py prints the plan, each choice with its reason, and hands train()
    a config holding it as one record (config.json is that config)."""
    from epi_orm_keras import plan, training
    from epi_orm_keras.commands import train

    seen = {}

    def fake_train(cfg, **kwargs):
        seen["cfg"] = cfg
        return {"step": 0, "best_badpix": None, "interrupted": False}

    monkeypatch.setattr(plan, "_gpu_bf16", lambda: None)
    monkeypatch.setattr(plan, "_cpu_flags", lambda: set())
    monkeypatch.setattr(training, "train", fake_train)
    assert train.main(["--run-dir", str(tmp_path / "run"), "--data-dir", str(tmp_path),
                       "--precision", "auto"]) == 0
    out = capsys.readouterr().out
    assert "--precision: fp32 (auto: no bf16 matrix units" in out
    assert "--backend: tensorflow (Keras is already imported with it)" in out
    assert "--jit-compile: off (a TensorFlow graph without XLA on a CPU" in out \
        or plan._cuda_visible()
    cfg = seen["cfg"]
    assert cfg.precision == "auto" and cfg.execution.precision == "fp32"
    assert cfg.to_dict()["plan"] == cfg.execution.to_dict()
    assert cfg.to_dict()["plan"]["reasons"]["backend"] == "Keras is already imported with it"


# ----------------------------------------------------------------- one-line refusals

def test_a_backend_that_is_not_installed_is_refused_in_one_line(monkeypatch, capsys, tmp_path):
    from epi_orm_keras import backends
    from epi_orm_keras.commands import evaluate, train

    monkeypatch.setitem(backends.BACKEND_MODULES, "jax", "no_such_module_for_the_test")
    monkeypatch.delenv("KERAS_BACKEND", raising=False)
    assert evaluate.main(["--backend", "jax", "--synthetic", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err == "error: backend 'jax' is not installed: pip install jax\n"
    assert train.main(["--backend", "jax", "--run-dir", str(tmp_path / "r"), "--steps", "1"]) == 2
    assert capsys.readouterr().err == err
    assert not (tmp_path / "o").exists()


def test_duplicate_validation_scenes_are_refused_before_work(tmp_path, capsys):
    from epi_orm_keras.commands import cache as cache_command

    code = cache_command.main(["build", "--out", str(tmp_path / "c.h5"), "--synthetic", "1",
                               "--val-scenes", "synthetic", "synthetic", "--texture-scenes"])
    assert code == 2
    assert capsys.readouterr().err == ("error: --val-scenes names synthetic twice; each "
                                       "validation scene is stored once under its name\n")
    assert not (tmp_path / "c.h5").exists()


def test_benchmark_scripts_refuse_an_unknown_scene_in_one_line(capsys, data_dir):
    from benchmarks import patches

    assert patches.main(["--scene", "nosuch", "--data-dir", str(data_dir)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: unknown scene 'nosuch'") and err.count("\n") == 1


def test_patch_stream_is_not_listed_by_keras(small_cache):
    """A run of 10^9 steps is streamed: Keras sees no batch count to list,
    and its adapter yields the same batches in the same order."""
    from keras.src.trainers.data_adapters.py_dataset_adapter import PyDatasetAdapter

    from epi_orm_keras import cache
    from epi_orm_keras.config import MAX_STEPS
    from epi_orm_keras.sampling import PatchDataset

    batches = PatchDataset(cache.load_cache(small_cache, "top-first").train, 4, MAX_STEPS)
    assert batches.num_batches is None and len(batches) == MAX_STEPS
    stream = PyDatasetAdapter(batches, shuffle=False).get_numpy_iterator()
    for step in range(3):
        (x, y), label = next(stream)
        np.testing.assert_array_equal(label, batches[step][1])


def test_lf_dir_dot_is_named_by_its_real_folder(tmp_path, monkeypatch, small_weights, capsys):
    from epi_orm_keras.commands import evaluate

    scene = _tiny_scene(tmp_path / "my_capture", size=32)
    monkeypatch.chdir(scene)
    code = evaluate.main(["--lf-dir", ".", "--weights", str(small_weights), "--precision",
                          "fp32", "--no-progress", "--out", str(tmp_path / "o")])
    assert code == 0, capsys.readouterr().err
    assert (tmp_path / "o" / "disp_maps" / "my_capture.pfm").is_file()
    assert not (tmp_path / "o" / "disp_maps" / ".pfm").exists()
