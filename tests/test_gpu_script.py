"""benchmarks/gpu_train.py: what its bundle holds and the flags it takes (the
package under JAX without TensorFlow, as on the GPU machine it is written
for: tests/test_model.py::test_backends_agree)."""

import importlib.util
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("gpu_train", ROOT / "benchmarks" / "gpu_train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bundle_holds_the_cross_views_gt_and_texture_centres_only(data_dir, tmp_path):
    from epi_orm_keras import cache, lightfield

    source = tmp_path / "data" / "additional"
    source.mkdir(parents=True)
    shutil.copytree(data_dir / "additional" / "antinous", source / "antinous")
    shutil.copytree(data_dir / "additional" / "greek", source / "greek")
    (source / "antinous" / "notes.txt").write_text("not read by the cache")
    copied = _script().copy_scenes(tmp_path / "data", tmp_path / "bundle")
    held = tmp_path / "bundle" / "hci" / "additional"
    antinous = sorted(p.name for p in (held / "antinous").iterdir())
    assert len(antinous) == 17 + 2 and "gt_disp_lowres.pfm" in antinous
    assert "parameters.cfg" in antinous and "notes.txt" not in antinous
    assert sorted(p.name for p in (held / "greek").iterdir()) == ["input_Cam040.png",
                                                                  "parameters.cfg"]
    assert len(copied) == 21
    lf = lightfield.read_light_field(held / "antinous")
    assert lf.gt_disp is not None and lf.shape == (512, 512)
    # The bundle is a dataset root the cache takes like the original.
    settings = cache.CacheSettings(data_dir=str(tmp_path / "bundle" / "hci"), synthetic=0)
    assert [p.name for p in cache.training_scenes(settings)] == ["antinous"]

    shutil.copytree(data_dir / "training" / "cotton", source / "cotton")
    with pytest.raises(SystemExit, match="'cotton' is one of the paper's reported scenes"):
        _script().copy_scenes(tmp_path / "data", tmp_path / "bundle")


def test_run_flags_are_train_configs_with_the_gpu_defaults(tmp_path):
    """`run` takes train.py's flags (generated from TrainConfig), starting from
    GPU_DEFAULTS; a bad value is refused like train.py refuses it."""
    from epi_orm_keras.config import TrainConfig

    script = _script()
    seen = {}
    script._run = lambda args: seen.__setitem__("args", args) or 0
    script.main(["run", "--out", str(tmp_path / "out"), "--lr", "3e-5", "--freeze-bn",
                 "--filters", "16", "--refocus", "2", "--bundle", str(tmp_path / "b")])
    cfg = script.run_config(seen["args"], tmp_path / "scratch")
    assert isinstance(cfg, TrainConfig) and cfg.lr == 3e-5 and cfg.freeze_bn
    assert cfg.model.filters == 16 and cfg.data.refocus == 2 and cfg.data.synthetic == 8
    assert (cfg.lr_schedule, cfg.precision, cfg.seed, cfg.epochs) == ("cosine", "bf16", 17, 8)
    assert cfg.data.data_dir == str(tmp_path / "b" / "hci")
    assert cfg.run_dir == str(tmp_path / "scratch" / "run") and cfg.init_weights == "epi_orm_hci"
    script.main(["run", "--out", str(tmp_path / "o"), "--init-weights", "none"])
    assert script.run_config(seen["args"], tmp_path).init_weights is None
    with pytest.raises(SystemExit):
        script.main(["run", "--out", str(tmp_path / "o"), "--lr", "-1"])
