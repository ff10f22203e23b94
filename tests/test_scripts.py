"""Every script outside the package runs: each benchmark, study and results
script called through its ``main`` on the tiny fixtures, its output checked
against what it was given. (speed, equal_learning, gpu_train, the symmetric
augmentation study and results/tables have tests of their own.)"""

from __future__ import annotations

import json

import numpy as np
import pytest

from epi_orm_keras import hci


@pytest.fixture
def policy():
    """Scripts that set Keras' global dtype policy leave it as they found it."""
    import keras

    before = keras.config.dtype_policy().name
    yield
    keras.config.set_dtype_policy(before)


@pytest.fixture(scope="module")
def band_cache(tmp_path_factory, data_dir):
    """A cache of antinous alone, its bottom 128 rows held out (refocus 0)."""
    from epi_orm_keras import cache
    from epi_orm_keras.config import CacheSettings

    path = tmp_path_factory.mktemp("bands") / "bands.h5"
    settings = CacheSettings(data_dir=str(data_dir), refocus=0, synthetic=0, texture_scenes=(),
                             holdout_scenes=("antinous",), val_scenes=())
    cache.build_cache(path, settings, log=lambda *a: None)
    return path


@pytest.mark.slow
def test_confidence_ranks_the_pixels_of_its_grid(data_dir, small_weights, tmp_path, capsys):
    from benchmarks import confidence

    out = tmp_path / "c.json"
    assert confidence.main(["--scene", "cotton", "--data-dir", str(data_dir), "--weights",
                            str(small_weights), "--stride", "60", "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    side = len(range(hci.EVAL_BORDER, 512 - hci.EVAL_BORDER, 60))
    assert record["pixels"] == side * side
    for name in ("median_of_8", "single"):
        curve = record[name]["badpix_0.07"]
        assert len(curve) == len(confidence.FRACTIONS) and all(0 <= v <= 100 for v in curve)
    assert "AUSE" in capsys.readouterr().out


@pytest.mark.slow
def test_prediction_path_times_both_precisions(data_dir, small_weights, capsys):
    from benchmarks import prediction_path

    assert prediction_path.main(["--scene", "cotton", "--data-dir", str(data_dir), "--weights",
                                 str(small_weights), "--rows", "100", "101"]) == 0
    out = capsys.readouterr().out
    assert out.count("(512 pixels of cotton)") == 2 and "bf16 / fp32" in out


def test_prediction_path_refuses_rows_outside_the_scene(data_dir, small_weights, capsys):
    from benchmarks import prediction_path

    assert prediction_path.main(["--scene", "cotton", "--data-dir", str(data_dir), "--weights",
                                 str(small_weights), "--rows", "500", "600"]) == 2
    assert "outside the scene's 0..512" in capsys.readouterr().err


@pytest.mark.slow
def test_patches_cuts_what_the_original_loop_cuts(data_dir, capsys):
    from benchmarks import patches

    patches.main(["--scene", "cotton", "--data-dir", str(data_dir), "--loop-rows", "1"])
    out = capsys.readouterr().out
    assert "232324 interior patch pairs (482x482)" in out and "patches identical: True" in out


@pytest.mark.slow
def test_evaluate_rss_reports_the_evaluation(data_dir, small_weights, tmp_path, capsys):
    from test_evaluate import _cropped_copy

    from benchmarks import evaluate_rss

    _cropped_copy(data_dir / "training" / "cotton", tmp_path / "cotton40", 40)
    code = evaluate_rss.main(["--lf-dir", str(tmp_path / "cotton40"), "--weights",
                              str(small_weights), "--out", str(tmp_path / "e")])
    assert code == 0
    assert "exit 0" in capsys.readouterr().out
    assert json.loads((tmp_path / "e" / "metrics.json").read_text())["scenes"][0]["scene"] == \
        "cotton40"


@pytest.mark.slow
def test_precise_bn_scores_each_batch_count(small_cache, tiny_model, policy, capsys, tmp_path):
    from benchmarks import precise_bn
    from epi_orm_keras.model import build_model

    build_model(tiny_model()).save(tmp_path / "shallow.keras")     # the cache's patch width
    assert precise_bn.main(["--weights", str(tmp_path / "shallow.keras"), "--cache", str(small_cache),
                            "--batches", "2", "--batch-size", "8", "--val-pixels", "40",
                            "--mixed-precision", "fp32"]) == 0
    out = capsys.readouterr().out
    assert "moving averages (as saved)" in out
    assert "recomputed, 2 batches" in out


@pytest.mark.slow
def test_score_bands_scores_the_truth_band(band_cache, small_weights, tmp_path):
    from benchmarks.five_scenes import score_bands

    out, log = tmp_path / "bands.json", tmp_path / "log.csv"
    log.write_text(f"step,{score_bands.MONITOR}\n500,34.5\n1000,32.0\n1500,33.0\n")
    assert score_bands.main(["--cache", str(band_cache), "--weights", "epi_orm_hci",
                             str(small_weights), "--pixels", "64", "--out", str(out),
                             "--log", str(log), "--training-rows"]) == 0
    record = json.loads(out.read_text())
    preset, row = record["scores"]["epi_orm_hci"], record["scores"][str(small_weights)]
    assert row[score_bands.TRUTH]["pixels"] == 64 and row["teacher_mean_badpix_0.07"] is None
    assert preset[score_bands.TRAINING_ROWS]["pixels"] == 64         # not counted as a teacher
    assert 0 <= row[score_bands.TRUTH]["badpix_0.07"] <= 100
    ruled = record["verdicts"][str(small_weights)]
    gain = preset[score_bands.TRUTH]["badpix_0.07"] - row[score_bands.TRUTH]["badpix_0.07"]
    assert ruled["gain"] == pytest.approx(gain) and ruled["spread"] == pytest.approx(2.5)
    assert ruled["replaces"] == (gain > 2.5)


def _band_row(truth, teacher_mean):
    from benchmarks.five_scenes import score_bands

    return {score_bands.TRUTH: {"badpix_0.07": truth}, "teacher_mean_badpix_0.07": teacher_mean}


def test_replacement_rule_weighs_the_gain_against_the_last_three_validations():
    from benchmarks.five_scenes import score_bands

    log = [{score_bands.MONITOR: v} for v in ("40.0", "", "30.5", "29.0", "31.5")]
    assert score_bands.rule_spread(log) == pytest.approx(2.5)    # 31.5 - 29.0, the last three
    preset = _band_row(28.78, 35.84)
    won = score_bands.verdict(preset, _band_row(26.0, 35.0), 2.5)
    assert won["gain"] == pytest.approx(2.78) and won["replaces"]
    assert won["teacher_mean_change"] == pytest.approx(-0.84)
    assert not score_bands.verdict(preset, _band_row(26.5, 35.0), 2.5)["replaces"]   # 2.28 <= 2.5
    assert not score_bands.verdict(preset, _band_row(20.0, 36.0), 2.5)["replaces"]   # teachers worse
    assert score_bands.verdict(_band_row(28.78, None), _band_row(20.0, None), 2.5)["replaces"]
    with pytest.raises(ValueError, match="three validations .* has 2"):
        score_bands.rule_spread(log[:3])


def test_band_picks_are_the_pixels_training_validates_on():
    from benchmarks.five_scenes import score_bands
    from epi_orm_keras import epi, hci
    from epi_orm_keras.cache import CachedScene
    from epi_orm_keras.validation import validation_pixels

    side = 2 * hci.EVAL_BORDER + 12
    views = np.zeros((9, side, side, 3), np.float32)
    stacks = epi.make_stacks(views, views, 1, "top-first")
    scene = lambda name: CachedScene.from_stacks(name, stacks, np.zeros((side, side), np.float32))  # noqa: E731
    val = [scene("antinous_holdout"), scene("synthetic_val"), scene("vinyl_holdout")]
    rows = scene(score_bands.TRAINING_ROWS)
    picks = score_bands.band_picks(val, 20, 0, [rows])
    training = validation_pixels(val, 20, hci.EVAL_BORDER, 0)     # what training validates on
    assert [p[0].name for p in picks] == ["antinous_holdout", "vinyl_holdout",
                                         score_bands.TRAINING_ROWS]
    for got, want in zip(picks[:2], (training[0], training[2])):
        np.testing.assert_array_equal(got[1], want[1])
        np.testing.assert_array_equal(got[2], want[2])
    # Drawing the bands alone would give vinyl other pixels (the draw is sequential).
    alone = validation_pixels([val[0], val[2]], 20, hci.EVAL_BORDER, 0)
    assert not np.array_equal(alone[1][1] * side + alone[1][2], picks[1][1] * side + picks[1][2])


def test_score_bands_refuses_a_short_log_before_scoring(tmp_path, capsys):
    from benchmarks.five_scenes import score_bands

    log = tmp_path / "log.csv"
    log.write_text(f"step,{score_bands.MONITOR}\n500,34.5\n")
    assert score_bands.main(["--cache", str(tmp_path / "absent.h5"), "--weights", "epi_orm_hci",
                             "--log", str(log)]) == 2
    assert f"--log {log}: the rule needs three validations" in capsys.readouterr().err


@pytest.mark.slow
def test_tta_scores_every_combination(data_dir, small_weights, tmp_path, capsys):
    from benchmarks import tta

    out = tmp_path / "tta"
    assert tta.main(["--weights", str(small_weights), "--data-dir", str(data_dir), "--out",
                     str(out), "--pixels", "32", "--only", "antinous_holdout"]) == 0
    (scores,) = json.loads((out / "tta.json").read_text()).values()
    assert set(tta.COMBINATIONS) <= set(scores["antinous_holdout"])
    assert "median of 8" in capsys.readouterr().out


def test_tta_refuses_a_missing_weights_file(data_dir, tmp_path, capsys):
    from benchmarks import tta

    with pytest.raises(SystemExit):
        tta.main(["--weights", str(tmp_path / "none.keras"), "--data-dir", str(data_dir),
                  "--out", str(tmp_path / "o")])
    assert "none.keras" in capsys.readouterr().err


@pytest.mark.slow
def test_ablation_trains_and_scores_a_variant(data_dir, tmp_path, monkeypatch, policy, capsys):
    import dataclasses

    from epi_orm_keras import cache, training
    from experiments.ablation import ablation

    @dataclasses.dataclass(frozen=True)
    class Settings(cache.CacheSettings):      # no texture centres, a small validation scene
        texture_scenes: tuple = ()
        synthetic_size: tuple = (64, 64)

    @dataclasses.dataclass
    class Config(training.TrainConfig):      # small batches
        batch_size: int = 8
        bn_batches: int = 2

    monkeypatch.setattr(cache, "CacheSettings", Settings)
    monkeypatch.setattr(training, "TrainConfig", Config)
    monkeypatch.setitem(ablation.VARIANTS, "tiny", ("tiny (no EPIR, no synthetic)",
                                                    dict(use_orm=True, refocus=0, synthetic=0)))
    out = tmp_path / "ablation"
    assert ablation.main(["--steps", "2", "--filters", "4", "--pixels", "50", "--variants",
                          "tiny", "--out", str(out), "--data-dir", str(data_dir),
                          "--precision", "fp32"]) == 0
    row = json.loads((out / "ablation.json").read_text())["results"]["tiny (no EPIR, no synthetic)"]
    assert row["steps"] == 2 and 0 <= row["holdout"]["badpix_0.07"] <= 100
    assert np.isfinite(row["mse_x100"])
    assert "| tiny (no EPIR, no synthetic) |" in capsys.readouterr().out


def test_ablation_refuses_a_flag_out_of_range(capsys):
    from experiments.ablation import ablation

    with pytest.raises(SystemExit):
        ablation.main(["--steps", "0"])
    assert "--steps must be in 1.." in capsys.readouterr().err


@pytest.mark.slow
def test_keep_checkpoint_keeps_the_newest_weights_and_replaces_the_last(tmp_path, tiny_config,
                                                                         capsys):
    """On a run folder written by hand (config.json and two checkpoints)."""
    import epi_orm_keras
    from benchmarks.five_scenes import keep_checkpoint
    from epi_orm_keras.model import build_model
    from epi_orm_keras.optimizer import compile_model
    from epi_orm_keras.run_folder import RunRecord, RunState, save_checkpoint

    run = tmp_path / "run"
    run.mkdir()
    cfg = tiny_config(run, 10)
    (run / "config.json").write_text(json.dumps(RunRecord(cfg, "r").to_dict()))
    models = []
    for step in (5, 10):
        model = build_model(cfg.model)
        compile_model(model, 1e-3)
        save_checkpoint(run, model, RunState(step=step, run_id="r"))
        models.append(model)
    out = tmp_path / "kept" / "checkpoint"
    for _ in range(2):                       # the second call replaces the first folder
        assert keep_checkpoint.main(["--run-dir", str(run), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.parent.iterdir()) == ["checkpoint"]
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["steps_done"] == 10 and meta["keeps"].endswith("at step 10")
    kept = epi_orm_keras.load(out)
    for a, b in zip(kept.get_weights(), models[1].get_weights()):
        np.testing.assert_array_equal(a, b)
    assert "kept step 10" in capsys.readouterr().out


@pytest.mark.slow
def test_saving_times_both_paths_and_leaves_the_cache_filled(capsys):
    from keras.src.backend.common import global_state

    from benchmarks import saving
    from epi_orm_keras.keras_fixes import SKIPSET_KEY

    assert saving.main(["--filters", "2", "--repeats", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in lines] == ["keras' own path", "skip sets cached"]
    assert all("filters 2, median of 1" in line for line in lines)
    assert global_state.get_global_attribute(SKIPSET_KEY.format("Layer")) is not None

