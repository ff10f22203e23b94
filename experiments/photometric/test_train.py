"""The photometric study through the core's seams: a scene folder without
GT (kind "none") beside a synthetic scene with GT, trained with the input
loss; the core alone refuses such a source."""

import shutil

import keras
import numpy as np
import pytest

from epi_orm_keras import cache, sampling, sources
from epi_orm_keras.config import ModelConfig
from epi_orm_keras.run_folder import read_log
from epi_orm_keras.optimizer import compile_model
from epi_orm_keras.training import TrainConfig, TrainConfigError, TrainingHooks, train
from experiments.photometric import loss


@pytest.mark.slow
def test_scene_without_gt_trains_with_the_photometric_loss(data_dir, tmp_path, tiny_data):
    """greek (no GT) through --extra-scenes: its samples carry no label, the
    loss is MAE + weight x photometric, the core without the study's loss
    refuses it, and a test scene is refused as such a source."""
    greek = tmp_path / "scenes" / "greek"
    shutil.copytree(data_dir / "additional" / "greek", greek)
    data = tiny_data(extra_scenes=(str(greek),))
    cfg = TrainConfig(run_dir=str(tmp_path / "run"), total_steps=4, steps_per_epoch=4,
                      batch_size=16, val_pixels=50, bn_batches=1,
                      model=ModelConfig(filters=4), data=data)
    with pytest.raises(TrainConfigError, match=r"\['greek'\] have no GT"):
        train(cfg, log=lambda *a: None, verbose=0)
    hooks = TrainingHooks(name="photometric", input_loss=loss.PhotometricWhereUnlabelled(0.5))
    cfg = TrainConfig(**{**cfg.__dict__, "run_dir": str(tmp_path / "run2")})
    result = train(cfg, log=lambda *a: None, verbose=0, hooks=hooks)
    assert result["step"] == 4
    assert np.isfinite(float(read_log(tmp_path / "run2" / "log.csv")[0]["loss"]))
    data_cache = cache.load_cache(tmp_path / "run2" / "cache.h5", "top-first")
    assert data_cache.train_names == ["greek", "synthetic_1000"]
    assert data_cache.kinds() == {"greek": "none", "synthetic_1000": "gt"}
    assert np.isnan(data_cache.train[0].levels[0].label).all()
    x, labels = sampling.PatchDataset(data_cache.train, 64, 1, seed=0)[0]
    unlabelled = np.isnan(labels.reshape(-1))
    assert 0 < unlabelled.sum() < 64
    # The loss fit minimised: compute_loss through the model's input_loss, from the inputs.
    model = keras.saving.load_model(tmp_path / "run2" / "last.keras")
    assert model.input_loss is None                     # not saved; a resume attaches it
    compile_model(model, 1e-3, input_loss=loss.PhotometricWhereUnlabelled(0.5))
    pred = model.predict_on_batch(x)
    want = np.where(unlabelled, 0.5 * keras.ops.convert_to_numpy(loss.photometric_error(
        x["input_x"], x["input_y"], pred)), np.abs(pred.reshape(-1) - np.nan_to_num(labels.reshape(-1))))
    got = float(keras.ops.convert_to_numpy(model.compute_loss(x=x, y=labels, y_pred=pred)))
    assert got == pytest.approx(float(want.mean()), rel=1e-5)
    # A resume needs the study's command: config.json names it.
    more = TrainConfig(**{**cfg.__dict__, "total_steps": 8})
    other = TrainingHooks(name="other", input_loss=hooks.input_loss)
    with pytest.raises(TrainConfigError, match="made with the study 'photometric'; resume it "
                                               "with the same command, not the study 'other'"):
        train(more, resume=True, log=lambda *a: None, verbose=0, hooks=other)
    cotton = tmp_path / "scenes2" / "cotton"
    shutil.copytree(data_dir / "training" / "cotton", cotton)
    with pytest.raises(cache.CacheError, match="'cotton' is one of the paper's reported scenes"):
        sources.fingerprint(tiny_data(extra_scenes=(str(cotton),)))


@pytest.mark.slow
def test_a_refused_study_command_changes_nothing_and_a_resume_keeps_its_weight(tmp_path,
                                                                             capsys):
    """The study's CLI on a folder that holds a run, without --resume: refused,
    every file byte-identical; --resume with another weight: refused naming
    both; the weight lives in config.json's study_settings."""
    import json

    from experiments.photometric import train as study

    run = tmp_path / "run"
    flags = ["--run-dir", str(run), "--synthetic", "1", "--synthetic-size", "64", "64",
             "--refocus", "1", "--filters", "4", "--steps", "2", "--steps-per-epoch", "2",
             "--batch-size", "8", "--val-pixels", "20", "--bn-batches", "1",
             "--data-dir", str(tmp_path / "no_data_here"), "--texture-scenes"]
    (tmp_path / "no_data_here").mkdir()
    assert study.main(flags + ["--photometric-weight", "1.0"]) == 0
    saved = json.loads((run / "config.json").read_text())
    assert saved["study"] == "photometric" and saved["study_settings"] == {
        "photometric_weight": 1.0}
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    assert study.main(flags + ["--photometric-weight", "5.0"]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    assert study.main(flags + ["--resume", "--steps", "4", "--photometric-weight", "5.0"]) == 2
    err = capsys.readouterr().err
    assert '{"photometric_weight": 1.0}' in err and '{"photometric_weight": 5.0}' in err
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
