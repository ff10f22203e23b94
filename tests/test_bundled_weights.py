"""The committed weights reproduce the cotton figures recorded in
weights/epi_orm_hci.results.json (and RESULTS.md) within 0.05."""

import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ROOT / "weights" / "epi_orm_hci.weights.h5"
RECORD = ROOT / "weights" / "epi_orm_hci.results.json"


@pytest.mark.slow
def test_bundled_weights_reproduce_cotton(data_dir):
    if not WEIGHTS.is_file():
        pytest.skip(f"no bundled weights at {WEIGHTS}")
    from epi_orm_keras import epi, io, metrics
    from epi_orm_keras.evaluation import predict_disparity
    from epi_orm_keras.weights import load_model_file

    record = json.loads(RECORD.read_text())
    assert record["validation"] not in metrics.TEST_SCENES
    model, cfg, _ = load_model_file(WEIGHTS)
    lf = io.load_scene("cotton", data_dir)
    disp = predict_disparity(model, epi.stacks_from_light_field(lf, cfg.patch), batch_size=2048,
                             progress=False)
    got = metrics.compute_metrics(disp, lf.gt_disp)
    for key in ("badpix_0.07", "badpix_0.03", "badpix_0.01", "mse_x100"):
        assert got[key] == pytest.approx(record["cotton"][key], abs=0.05), key
    assert np.isfinite(disp).all()
