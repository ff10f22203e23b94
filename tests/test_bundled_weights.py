"""The bundled preset reproduces the cotton figures recorded in its
metadata.json (and RESULTS.md).

The full 512x512 map takes minutes on a 2-core CPU, so the test predicts every
10th row and column of the evaluated region (2,401 pixels, each an independent
prediction) and compares with the figures recorded for exactly those pixels;
the full map's figures are checked to lie near them. The
test-time symmetries (``evaluate.py --tta``, 8 predictions a pixel) are checked
on every 20th row and column (625 pixels).
"""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from epi_orm_keras.metrics import HCI_KEYS as KEYS
from epi_orm_keras.presets import BUNDLED_PRESET, METADATA_FILE, PRESET_DIR, WEIGHTS_FILE

ROOT = Path(__file__).resolve().parents[1]

WEIGHTS = PRESET_DIR / BUNDLED_PRESET / WEIGHTS_FILE
RECORD = PRESET_DIR / BUNDLED_PRESET / METADATA_FILE


@pytest.mark.slow
def test_bundled_weights_reproduce_cotton(data_dir):
    from epi_orm_keras import data_folder, epi, hci, inference, metrics, symmetry
    from epi_orm_keras.weights import load_model_file

    record = json.loads(RECORD.read_text())
    # The record describes this very file.
    assert record["preset"] == BUNDLED_PRESET
    assert hashlib.sha256(WEIGHTS.read_bytes()).hexdigest() == record["weights_sha256"]
    assert record["validation"] not in hci.TEST_SCENES
    model = load_model_file(BUNDLED_PRESET)
    cfg = model.model_config
    assert cfg.input_y_order == "top-first"              # trained on the training layout
    model = inference.inference_model(model)             # as evaluate.py predicts
    lf = data_folder.load_scene("cotton", data_dir)
    stacks = epi.stacks_from_light_field(lf, cfg.patch)
    grid = np.arange(hci.EVAL_BORDER, 512 - hci.EVAL_BORDER, 10)
    ys, xs = (a.ravel() for a in np.meshgrid(grid, grid, indexing="ij"))
    px, py = epi.cut_patch_pairs(stacks, ys, xs)
    disp = np.full(lf.shape, np.nan, dtype=np.float32)
    disp[ys, xs] = inference.predict_patches(model, px, py, batch_size=1024)
    got = metrics.compute_metrics(disp, lf.gt_disp)
    assert got["pixels"] == 49 * 49
    for key in KEYS:
        # One pixel is 0.042 BadPix points here: the tolerance allows float rounding only.
        assert got[key] == pytest.approx(record["cotton_every_10th_pixel"][key], abs=0.03), key
        # The sample stands for the full map (MSE, outlier-driven, least closely).
        assert got[key] == pytest.approx(record["cotton"][key], rel=0.1), key

    # --tta on the 20th rows and columns (a subset of the pixels above).
    sub = ((ys - hci.EVAL_BORDER) % 20 == 0) & ((xs - hci.EVAL_BORDER) % 20 == 0)
    tta = np.full(lf.shape, np.nan, dtype=np.float32)
    # One batch of all 625 per copy (padding to 1024 would predict 1.6x as many).
    tta[ys[sub], xs[sub]] = np.median(inference.predict_patches(
        model, px[sub], py[sub], int(sub.sum()), symmetry.SYMMETRIES), axis=0)
    got_tta = metrics.compute_metrics(tta, lf.gt_disp)
    single = np.where(np.isfinite(tta), disp, np.nan)
    got_single = metrics.compute_metrics(single, lf.gt_disp)
    assert got_tta["pixels"] == got_single["pixels"] == 25 * 25
    for key in KEYS:
        # One pixel is 0.16 BadPix points here: float rounding only.
        assert got_tta[key] == pytest.approx(record["cotton_every_20th_pixel_tta"][key],
                                             abs=0.05), key
        assert got_tta[key] < got_single[key], key             # better on every figure


def test_readme_status_table_quotes_the_record():
    """The README's status table carries the recorded cotton figures (its one
    home is the weights record), rounded as shown, and the paper's from hci."""
    from epi_orm_keras import hci

    record = json.loads(RECORD.read_text())
    readme = (ROOT / "README.md").read_text()
    table = readme[:readme.index("## Install and run")]
    for key in ("cotton", "cotton_tta"):
        figures = record[key]
        assert f"{figures['badpix_0.07']:.2f} / {figures['mse_x100']:.3f}" in table, key
    paper = hci.PAPER_RESULTS["cotton"]["EPI-ORM"]
    assert f"{paper[0]:.3f} / {paper[1]:.3f}" in table
