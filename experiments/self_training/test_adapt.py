"""Test-time adaptation (adaptation.py, adapt.py) through evaluate.py's
per-scene seam."""

import json
import re

import imageio.v3 as iio
import keras
import numpy as np
import pytest

from epi_orm_keras import lightfield
from experiments.self_training import adapt as adapt_cli
from experiments.self_training import adaptation, config


def _crop_scene(src, dst, y0, x0, size):
    """A size x size crop of an HCI scene folder (views, cfg) in the same layout."""
    dst.mkdir(parents=True)
    for view in src.glob("input_Cam*.png"):
        iio.imwrite(dst / view.name, iio.imread(view)[y0:y0 + size, x0:x0 + size])
    cfg = (src / "parameters.cfg").read_text()
    cfg = re.sub(r"(image_resolution_[xy]_px\s*=\s*)\d+", rf"\g<1>{size}", cfg)
    (dst / "parameters.cfg").write_text(cfg)


@pytest.mark.slow
def test_adapt_fine_tunes_a_copy_on_the_scenes_own_pseudo_labels(small_weights, data_dir,
                                                                  tmp_path, capsys):
    """--adapt: a copy of the weights is fine-tuned on the scene's confident
    pseudo labels (BN statistics kept), the weights file is unchanged, the
    time is in the runtime, and the row is labelled as adapted."""
    crop = tmp_path / "greekcrop"
    _crop_scene(data_dir / "additional" / "greek", crop, 200, 240, 48)
    lf = lightfield.read_light_field(crop)
    model = keras.saving.load_model(small_weights)
    before = [np.array(w) for w in model.weights]
    student, record = adaptation.adapt(model, lf, config.AdaptSettings(
        steps=3, threshold=10.0, stride=2, lr=1e-3, batch_size=16), batch_size=256,
        log=lambda *a: None)
    assert record["coverage"] == 1.0 and record["labelled_pixels"] == 24 * 24
    for w, b in zip(model.weights, before):
        np.testing.assert_array_equal(np.asarray(w), b)          # the teacher is untouched
    moved = {w.path: not np.allclose(np.asarray(w), b) for w, b in zip(student.weights, before)}
    assert any(moved[p] for p in moved if p.endswith("kernel"))
    assert not any(moved[p] for p in moved if "moving_" in p)    # BN statistics frozen
    code = adapt_cli.main(["--lf-dir", str(crop), "--weights", str(small_weights),
                           "--out", str(tmp_path / "o"), "--no-progress", "--adapt", "1",
                           "--adapt-stride", "4"])
    assert code == 0 and "+adapt 1" in capsys.readouterr().out
    summary = json.loads((tmp_path / "o" / "metrics.json").read_text())
    scene, = summary["scenes"]
    assert scene["weights"].endswith("+adapt 1") and scene["study"]["steps"] == 1
    assert scene["runtime_s"] >= scene["study"]["seconds"] > 0
    # No confident pixel: nothing adapted, said so, the row says 0 steps were run.
    student, record = adaptation.adapt(model, lf, config.AdaptSettings(
        steps=3, threshold=1e-9, stride=2), batch_size=256, log=lambda *a: None)
    assert student is None and record["steps"] == 0 and record["label"] == " (not adapted)"
    with pytest.raises(SystemExit):
        adapt_cli.main(["--adapt", str(config.MAX_STEPS + 1), "--lf-dir", str(crop)])
    assert "argument --adapt: must be in 1..20000" in capsys.readouterr().err
