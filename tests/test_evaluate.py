import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import oracles
import pytest

from epi_orm_keras.config import PatchConfig
from epi_orm_keras import data_folder, epi, formats, hci, lightfield

ROOT = Path(__file__).resolve().parents[1]


def test_cli_flags_are_the_config_fields_with_their_defaults(capsys):
    """evaluate.py's flags come from EvaluateConfig: no flag gives its defaults,
    --help shows them."""
    from epi_orm_keras.commands import evaluate as evaluate_cli

    from epi_orm_keras.config import EvaluateConfig

    assert evaluate_cli.parse_args([]) == EvaluateConfig()
    assert EvaluateConfig().batch_size == 512
    assert evaluate_cli.parse_args(["--scene", "dino", "--tta"]) == EvaluateConfig(
        scene=("dino",), tta=True)
    with pytest.raises(SystemExit):
        evaluate_cli.parse_args(["--help-all"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: 512)" in text and "(default: outputs/eval, or outputs/eval_N" in text
    with pytest.raises(SystemExit):                 # --help: the essentials, a screen
        evaluate_cli.parse_args(["--help"])
    short = capsys.readouterr().out
    assert len(short.splitlines()) <= 60 and "--batch-size" not in short
    assert all(f"--{name.replace('_', '-')}" in short for name in evaluate_cli.ESSENTIALS)


def _main(capsys, *args):
    """evaluate.main in this process (no interpreter start): (exit code, stdout, stderr)."""
    from epi_orm_keras.commands import evaluate as evaluate_cli

    args = list(args) if "--precision" in args else ["--precision", "fp32", *args]
    try:
        code = evaluate_cli.main(args)
    except SystemExit as exc:          # argparse errors
        code = exc.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_cli_errors(small_weights, data_dir, tmp_path, capsys):
    code, _, err = _main(capsys, "--scene", "boxes", "--data-dir", str(data_dir), "--weights",
                         str(small_weights), "--out", str(tmp_path / "o"))
    assert code == 2
    assert (f"scene 'boxes' is an HCI benchmark training scene that this data folder lacks: "
            f"expected at {data_dir / 'training' / 'boxes'} (does not exist)") in err
    assert hci.BENCHMARK_URL in err and "cotton" in err
    code, _, err = _main(capsys, "--scene", "cottn", "--data-dir", str(data_dir), "--weights",
                         str(small_weights), "--out", str(tmp_path / "o"))
    assert code == 2 and "unknown scene 'cottn'" in err
    code, _, err = _main(capsys, "--scene", "cotton", "--data-dir", str(tmp_path / "typo"),
                         "--weights", str(small_weights), "--out", str(tmp_path / "o"))
    assert code == 2 and f"--data-dir {tmp_path / 'typo'}: dataset folder not found" in err
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, _, err = _main(capsys, "--scene", "cotton", "--data-dir", str(data_dir), "--weights",
                         str(small_weights), "--out", str(blocker))
    assert code == 2 and f"--out {blocker}: exists and is not a folder" in err
    code, _, err = _main(capsys, "--scene", "cotton", "--lf-dir", str(tmp_path / "nolf"),
                         "--data-dir", str(data_dir), "--weights", str(small_weights),
                         "--out", str(tmp_path / "o"))
    assert code == 2 and f"--lf-dir {tmp_path / 'nolf'}: light-field folder not found" in err
    assert not (tmp_path / "o" / "disp_maps").exists()          # refused before cotton ran
    code, _, err = _main(capsys, "--batch-size", "0", "--weights", str(small_weights))
    assert code == 2 and "--batch-size must be >= 1, got 0" in err
    code, _, err = _main(capsys, "--scene", "cotton", "--data-dir", str(data_dir), "--weights",
                         str(small_weights), "--out", str(blocker / "sub"))
    assert code == 2 and f"--out {blocker / 'sub'}: cannot write there" in err
    broken = tmp_path / "broken"
    shutil.copytree(data_dir / "training" / "dino", broken)
    (broken / "input_Cam040.png").unlink()
    code, _, err = _main(capsys, "--lf-dir", str(broken), "--weights", str(small_weights),
                         "--out", str(tmp_path / "o"))
    assert code == 2 and "missing 1 view(s): input_Cam040.png" in err
    import keras

    wrong = tmp_path / "wrong.keras"
    keras.Sequential([keras.Input((3,)), keras.layers.Dense(1)]).save(wrong)
    code, _, err = _main(capsys, "--scene", "cotton", "--data-dir", str(data_dir), "--weights",
                         str(wrong), "--out", str(tmp_path / "o"))
    assert code == 2 and "wrong.keras: holds a Sequential" in err and "not an EPI-ORM model" in err
    damaged = tmp_path / "damaged.keras"
    damaged.write_bytes(small_weights.read_bytes()[:3000])
    code, _, err = _main(capsys, "--scene", "cotton", "--data-dir", str(data_dir), "--weights",
                         str(damaged), "--out", str(tmp_path / "o"))
    assert code == 2 and "damaged.keras: not a complete .keras file" in err and len(err) < 2000


@pytest.mark.slow
def test_cli_synthetic_flag_and_fallback(tmp_path, monkeypatch):
    """--synthetic yields the generated scene (with exact GT) before any named
    one; with nothing named and no dataset anywhere it is the fallback."""
    from epi_orm_keras.commands import evaluate as evaluate_cli

    lfs = evaluate_cli._light_fields(*evaluate_cli._scene_sources(evaluate_cli.parse_args(
        ["--synthetic", "--synthetic-seed", "4"])))
    lf = next(lfs)
    assert lf.name == "synthetic_4" and lf.gt_disp.shape == (512, 512)
    assert next(lfs, None) is None
    monkeypatch.delenv(data_folder.DATA_ENV, raising=False)
    monkeypatch.setattr(data_folder, "default_data_dir", lambda: None)
    generated, paths = evaluate_cli._scene_sources(evaluate_cli.parse_args([]))
    assert next(evaluate_cli._light_fields(generated, paths)).name == "synthetic_0"


def test_weights_labels():
    from epi_orm_keras.commands import evaluate as evaluate_cli

    paths = [Path("epi_orm_hci"), Path("EPI_test/model.hdf5"),
             Path("runs/a/best.keras"), Path("runs/b/best.keras"), Path("x/m.keras"),
             Path("y/m.keras"), Path("y/m.keras")]
    assert evaluate_cli.weights_labels(paths) == ["epi_orm_hci", "model", "a_best", "b_best",
                                                  "x_m", "y_m", "y_m_2"]


SIDE = 160


def _cropped_copy(source, target, side):
    """A scene folder's views, GT, masks and cfg cut to its top-left side x side."""
    target.mkdir(parents=True)
    for path in source.iterdir():
        if path.name.startswith("input_Cam") or path.name.endswith("_lowres.png"):
            iio.imwrite(target / path.name, iio.imread(path)[:side, :side])
        elif path.name == "gt_disp_lowres.pfm":
            formats.write_pfm(target / path.name, formats.read_pfm(path)[:side, :side])
        elif path.name == "parameters.cfg":
            text = path.read_text().replace("image_resolution_x_px = 512",
                                            f"image_resolution_x_px = {side}")
            (target / path.name).write_text(text.replace("image_resolution_y_px = 512",
                                                         f"image_resolution_y_px = {side}"))


@pytest.mark.slow
def test_cli_boxes_stand_in_compares_two_weights(small_weights, make_tiny_weights, data_dir,
                                                 tmp_path, capsys):
    """`--scene boxes` on a folder laid out like the benchmark (cotton's files,
    cropped to 160x160, as training/boxes), scored with two weights files side
    by side: full-size submission files, figures, per-mask metrics, the paper's row."""
    root = tmp_path / "hci"
    _cropped_copy(data_dir / "training" / "cotton", root / "training" / "boxes", SIDE)
    other = make_tiny_weights(tmp_path, 11, name="other")
    out = tmp_path / "out"
    code, stdout, err = _main(capsys, "--scene", "boxes", "--data-dir", str(root), "--weights",
                              str(small_weights), str(other), "--out", str(out), "--batch-size",
                              "2048", "--no-progress")
    assert code == 0, err[-3000:]
    assert "input_y view order top-first (recorded with the weights" in stdout
    gt = formats.read_pfm(root / "training" / "boxes" / "gt_disp_lowres.pfm")
    summary = json.loads((out / "metrics.json").read_text())
    assert [w["label"] for w in summary["weights"]] == ["tiny", "other"]
    assert {w["input_y_order"] for w in summary["weights"]} == {"top-first"}
    assert [(s["scene"], s["weights"]) for s in summary["scenes"]] == [("boxes", "tiny"),
                                                                       ("boxes", "other")]
    maps = {}
    for label, scene in zip(("tiny", "other"), summary["scenes"]):
        maps[label] = formats.read_pfm(out / label / "disp_maps" / "boxes.pfm")
        assert maps[label].shape == (SIDE, SIDE) and np.isfinite(maps[label]).all()
        runtime = (out / label / "runtimes" / "boxes.txt").read_text()
        assert runtime == f"{scene['runtime_s']:.6f}\n" and scene["runtime_s"] > 0
        assert iio.imread(out / label / "figures" / "boxes.png").ndim == 3
        assert set(scene["masks"]) == {"discontinuities", "planes", "smooth_surfaces"}
        assert scene["metrics"]["mse_x100"] == pytest.approx(oracles.mse100(maps[label], gt))
        assert scene["metrics"]["badpix_0.07"] == pytest.approx(oracles.badpix(maps[label], gt, 0.07))
        own = json.loads((out / label / "metrics.json").read_text())
        assert own["scenes"][0]["metrics"] == scene["metrics"]
        assert summary["mean"][label]["mse_x100"] == pytest.approx(oracles.mse100(maps[label], gt))
    assert np.abs(maps["tiny"] - maps["other"]).mean() > 1e-3      # two different networks
    figure = iio.imread(out / "figures" / "compare_boxes.png")
    assert figure.ndim == 3 and figure.shape[0] > figure.shape[1]   # three rows of two panels
    table = [line for line in stdout.splitlines() if line.split()[:1] == ["boxes"]]
    assert [line.split()[1] for line in table] == ["tiny", "other", "paper"]
    assert "13.373" in table[2] and "4.189" in table[2]          # the paper's boxes row
    table_file = (out / "table.txt").read_text()
    assert all(line in table_file for line in table)


@pytest.mark.slow
def test_cli_tta_writes_the_symmetry_median(spread_weights, data_dir, tmp_path, capsys):
    """--tta: the map is predict_maps over the 8 symmetries (each pixel the
    median of its 8 symmetric copies' predictions); metrics.json names them."""
    from epi_orm_keras import inference, symmetry
    from epi_orm_keras.weights import load_model_file

    from epi_orm_keras import metrics

    scene = tmp_path / "cotton40"
    _cropped_copy(data_dir / "training" / "cotton", scene, 40)
    out = tmp_path / "out"
    code, stdout, err = _main(capsys, "--lf-dir", str(scene), "--weights", str(spread_weights),
                              "--out", str(out), "--tta", "--no-progress")
    assert code == 0, err[-3000:]
    assert "--tta: each pixel the median over 8 symmetric copies" in stdout
    got = formats.read_pfm(out / "disp_maps" / "cotton40.pfm")
    model = load_model_file(spread_weights)
    stacks = epi.stacks_from_light_field(lightfield.read_light_field(scene), PatchConfig())
    want, _ = inference.predict_maps(model, stacks, progress=False,
                                     symmetries=symmetry.SYMMETRIES)
    np.testing.assert_allclose(got, want, atol=1e-5)
    plain, spread = inference.predict_maps(model, stacks, progress=False)
    assert spread is None
    assert np.abs(got - plain).mean() > 1e-3                 # 100x the tolerance
    summary = json.loads((out / "metrics.json").read_text())
    assert summary["scenes"][0]["tta"] == [symmetry.symmetry_name(s) for s in symmetry.SYMMETRIES]
    # The confidence map: the spread of the same 8 copies, and its sparsification curve.
    confidence = formats.read_pfm(out / "confidence" / "cotton40.pfm")
    ys, xs = np.array([0, 17, 39]), np.array([0, 22, 39])
    px, py = epi.cut_patch_pairs(stacks, ys, xs)
    copies = inference.predict_patches(model, px, py, 512, symmetry.SYMMETRIES)
    np.testing.assert_allclose(confidence[ys, xs], inference.confidence(
        copies.max(axis=0) - copies.min(axis=0)), atol=2e-4)
    curve = summary["scenes"][0]["sparsification"]
    gt = formats.read_pfm(scene / "gt_disp_lowres.pfm")
    want = metrics.sparsification(got, gt, confidence)
    assert set(curve) == set(want)
    for key, value in want.items():
        assert curve[key] == pytest.approx(value), key
    assert curve["badpix_0.07"][-1] == pytest.approx(summary["scenes"][0]["metrics"]["badpix_0.07"])
    table = (out / "table.txt").read_text()
    assert "most confident 25 / 50 / 75 / 90 / 100 % of pixels:" in table
    assert f"(AUSE {curve['ause_badpix_0.07']:.3f})" in table


def test_cli_keeps_finished_scenes_when_a_later_one_fails(small_weights, data_dir, tmp_path,
                                                          capsys):
    """A damaged view in the second scene stops the run with the file named;
    metrics.json and table.txt already hold the first scene."""
    good = tmp_path / "good"
    _crop_scene(data_dir / "training" / "cotton", good, 200, 200, 48)
    broken = tmp_path / "broken"
    shutil.copytree(good, broken)
    (broken / "input_Cam044.png").write_bytes(b"\x89PNG\r\n\x1a\n damaged")
    out = tmp_path / "o"
    code, _, err = _main(capsys, "--weights", str(small_weights), "--out", str(out),
                         "--no-progress", "--lf-dir", str(good), str(broken))
    assert code == 2 and "input_Cam044.png: cannot read image" in err
    summary = json.loads((out / "metrics.json").read_text())
    assert [s["scene"] for s in summary["scenes"]] == ["good"]
    assert summary["mean"]["badpix_0.07"] == summary["scenes"][0]["metrics"]["badpix_0.07"]
    assert (out / "table.txt").read_text().splitlines()[2].split()[:2] == ["good", "tiny"]


def _crop_scene(src, dst, y0, x0, size):
    """A size x size crop of an HCI scene folder (views, GT if any, cfg) in the same layout."""
    dst.mkdir(parents=True)
    for view in src.glob("input_Cam*.png"):
        iio.imwrite(dst / view.name, iio.imread(view)[y0:y0 + size, x0:x0 + size])
    if (src / "gt_disp_lowres.pfm").is_file():
        formats.write_pfm(dst / "gt_disp_lowres.pfm",
                             formats.read_pfm(src / "gt_disp_lowres.pfm")[y0:y0 + size,
                                                                             x0:x0 + size])
    cfg = (src / "parameters.cfg").read_text()
    cfg = re.sub(r"(image_resolution_[xy]_px\s*=\s*)\d+", rf"\g<1>{size}", cfg)
    (dst / "parameters.cfg").write_text(cfg)


@pytest.mark.slow
def test_cli_keras2_file_uses_the_test_script_layout(data_dir, tmp_path, capsys):
    """evaluate.py with the Keras-2 reference file on a 48x48 crop of cotton
    (the smallest that holds 5 reference pixels): by default the map equals
    the original network's outputs on the test-script patches
    (input_y bottom first), with --input-y-order top-first those on the
    training-layout patches."""
    reference = data_dir.parent / "keras2_reference"
    if not (reference / "original_define_epi_3out.hdf5").is_file():
        pytest.skip(f"needs the Keras-2 reference file in {reference}")
    with np.load(reference / "original_define_epi_3out_cotton.npz") as stored:
        pixels = stored["pixels"]
        want = {order: stored[f"pred_{layout}_layout_2"].reshape(-1)
                for order, layout in (("bottom-first", "test"), ("top-first", "train"))}
    size, margin = 48, 14
    best = max(((y0, x0) for y0 in range(0, 512 - size + 1, 8)
                for x0 in range(0, 512 - size + 1, 8)),
               key=lambda o: np.sum((pixels[:, 0] >= o[0] + margin) & (pixels[:, 0] < o[0] + size - margin)
                                    & (pixels[:, 1] >= o[1] + margin) & (pixels[:, 1] < o[1] + size - margin)))
    inside = ((pixels[:, 0] >= best[0] + margin) & (pixels[:, 0] < best[0] + size - margin)
              & (pixels[:, 1] >= best[1] + margin) & (pixels[:, 1] < best[1] + size - margin))
    assert inside.sum() >= 5
    scene = tmp_path / "cotton_crop"
    _crop_scene(data_dir / "training" / "cotton", scene, best[0], best[1], size)
    for order, flags in (("bottom-first", []), ("top-first", ["--input-y-order", "top-first"])):
        out = tmp_path / order
        code, stdout, err = _main(capsys, "--lf-dir", str(scene), "--weights",
                                  str(reference / "original_define_epi_3out.hdf5"), "--out",
                                  str(out), "--no-progress", *flags)
        assert code == 0, err[-3000:]
        keras2 = (reference / "original_define_epi_3out.hdf5").resolve()
        assert f"original_define_epi_3out: {keras2}; input_y view order {order}" in stdout
        assert "not used: S3_c_1_last" in stdout
        disp = formats.read_pfm(out / "disp_maps" / "cotton_crop.pfm")
        got = disp[pixels[inside, 0] - best[0], pixels[inside, 1] - best[1]]
        np.testing.assert_allclose(got, want[order][inside], atol=5e-4, rtol=0)
        summary = json.loads((out / "metrics.json").read_text())
        assert summary["weights"][0]["input_y_order"] == order
        assert summary["scenes"][0]["input_y_order"] == order


@pytest.mark.slow
def test_cli_never_mixes_two_runs_in_one_folder(small_weights, tmp_path, capsys):
    """A second run into an explicit --out is refused and leaves the first's
    files byte-identical; --overwrite removes the first's files only, and
    refuses a folder where the user added one; with no --out a run beside an
    earlier one writes the next free folder."""
    scene = tmp_path / "s"
    from epi_orm_keras import synthetic

    lf = synthetic.generate_light_field(2, synthetic.SyntheticConfig(height=36, width=36,
                                                                     min_size=8, max_size=20))
    scene.mkdir()
    for (row, col), view in lf.views.items():
        iio.imwrite(scene / lightfield.view_file_name(row, col), view)
    out = tmp_path / "out"
    args = ["--lf-dir", str(scene), "--weights", str(small_weights), "--no-progress",
            "--precision", "fp32"]
    assert _main(capsys, *args, "--out", str(out))[0] == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    code, _, err = _main(capsys, *args, "--out", str(out))
    assert code == 2 and f"--out {out}: holds an earlier evaluation" in err and "--overwrite" in err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    code, stdout, _ = _main(capsys, *args, "--out", str(out), "--overwrite")
    assert code == 0 and "--overwrite: removing the 6 files an earlier evaluation wrote" in stdout
    assert (out / "disp_maps" / "s.pfm").is_file()
    (out / "notes.txt").write_text("the user's")
    code, _, err = _main(capsys, *args, "--out", str(out), "--overwrite")
    assert code == 2 and "holds files evaluate did not write (notes.txt)" in err
    assert (out / "notes.txt").read_text() == "the user's" and (out / "disp_maps" / "s.pfm").is_file()
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        assert _main(capsys, *args)[0] == 0
        code, stdout, _ = _main(capsys, *args)
    finally:
        os.chdir(cwd)
    assert code == 0 and "writing eval_2 beside it" in stdout
    assert (tmp_path / "outputs" / "eval_2" / "disp_maps" / "s.pfm").is_file()


def test_bad_names_are_refused_before_keras_starts(tmp_path):
    """A typo in a scene name, a missing --lf-dir or weights file, and no
    dataset folder: one line each, and TensorFlow never imported."""
    script = ("import sys\n"
              "from epi_orm_keras.commands import evaluate\n"
              "codes = [evaluate.main(a) for a in (['--scene', 'cottn'], ['--lf-dir', 'nowhere'],"
              " ['--weights', 'none.keras'], ['--scene', 'cotton', '--data-dir', 'no_data'])]\n"
              "print(codes, 'tensorflow' in sys.modules, 'keras' in sys.modules)\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=60)
    assert proc.stdout.split("\n")[-2] == "[2, 2, 2, 2] False False", proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines[0].startswith("error: unknown scene 'cottn'")
    assert lines[1] == "error: --lf-dir nowhere: light-field folder not found"
    assert lines[2] == "error: --weights none.keras: no such file or preset"
    assert lines[3] == "error: --data-dir no_data: dataset folder not found"


def test_missing_data_folder_names_the_flag_the_variable_and_where_it_looked(monkeypatch):
    from epi_orm_keras import data_folder

    monkeypatch.delenv("EPI_ORM_DATA", raising=False)
    hint = data_folder.data_dir_hint()
    assert "--data-dir" in hint and "export EPI_ORM_DATA=" in hint
    assert "hci_dataset" in hint and "none of" in hint


def test_scene_figure_has_every_panel_and_colour_bar(synthetic_small):
    """With GT and a confidence map: centre view, disparity, GT, error map
    (legend, scores in its title), confidence; each map's colour bar labelled."""
    from epi_orm_keras import figures

    disp = synthetic_small.gt_disp + 0.1
    confidence = np.full(disp.shape, 0.5, np.float32)
    scores = {"badpix_0.07": 12.34, "mse_x100": 1.5}
    fig = figures.scene_figure(synthetic_small, disp, scores, confidence, "tiny")
    axes = fig.axes
    panels = [ax for ax in axes if ax.get_title()]
    assert [ax.get_title() for ax in panels] == [
        "centre view", "disparity (range of the GT)", "ground truth",
        "BadPix 0.07 12.34 %, MSE*100 1.500", "confidence (--tta)"]
    bars = [ax for ax in axes if not ax.get_title()]
    assert [ax.get_ylabel() for ax in bars] == ["disparity (px)", "disparity (px)",
                                                "confidence (1: the 8 copies agree)"]
    width_px = fig.get_size_inches()[0] * fig.dpi / 5     # a panel about the map's width
    assert width_px >= synthetic_small.shape[1]
    legend = panels[3].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["|error| > 0.07 px",
                                                          "not scored (border)"]
    assert fig._suptitle.get_text() == f"{synthetic_small.name} (tiny)"
    lo, hi = panels[1].images[0].get_clim()
    assert (lo, hi) == (float(np.nanmin(synthetic_small.gt_disp)),
                        float(np.nanmax(synthetic_small.gt_disp)))
    plain = figures.scene_figure(dataclasses.replace(synthetic_small, gt_disp=None), disp)
    assert [ax.get_title() for ax in plain.axes if ax.get_title()] == ["centre view", "disparity"]


@pytest.mark.slow
def test_cli_submission_checks_before_zipping(small_weights, data_dir, tmp_path, capsys):
    """--submission of a scene the benchmark does not score: refused in one
    line, no zip; a .zip name is required at parse time."""
    scene = tmp_path / "cotton40"
    _cropped_copy(data_dir / "training" / "cotton", scene, 40)
    code, out, err = _main(capsys, "--lf-dir", str(scene), "--weights", str(small_weights),
                           "--out", str(tmp_path / "o"), "--no-progress", "--submission",
                           str(tmp_path / "s.zip"))
    assert code == 2 and "'cotton40' is not one the benchmark scores" in err
    assert "precision" not in out and not (tmp_path / "o").exists()     # before any model
    assert not (tmp_path / "s.zip").exists()
    # an earlier run's maps zipped without predicting again
    run = tmp_path / "earlier"
    for folder, suffix, payload in (("disp_maps", ".pfm", None), ("runtimes", ".txt", b"2.5\n")):
        (run / folder).mkdir(parents=True)
        target = run / folder / f"cotton{suffix}"
        if payload is None:
            formats.write_pfm(target, np.zeros((512, 512), np.float32))
        else:
            target.write_bytes(payload)
    code, out, err = _main(capsys, "--from-run", str(run), "--submission", str(tmp_path / "e.zip"))
    assert code == 0, err
    assert f"submission {tmp_path / 'e.zip'}: cotton from {run}, checked and zipped" in out
    import zipfile

    assert sorted(zipfile.ZipFile(tmp_path / "e.zip").namelist()) == ["disp_maps/cotton.pfm",
                                                                      "runtimes/cotton.txt"]
    code, _, err = _main(capsys, "--submission", str(tmp_path / "s.tar"))
    assert code == 2 and "expected a .zip file name" in err


def _scored_scene(folder, size=48, seed=4):
    """A synthetic scene folder with GT, a rig and one region mask."""
    from epi_orm_keras import synthetic

    lf = synthetic.generate_light_field(seed, synthetic.SyntheticConfig(height=size, width=size,
                                                                        min_size=8, max_size=20))
    folder.mkdir(parents=True)
    for (row, col), view in lf.views.items():
        iio.imwrite(folder / lightfield.view_file_name(row, col), view)
    formats.write_pfm(folder / "gt_disp_lowres.pfm", lf.gt_disp)
    (folder / "parameters.cfg").write_text(
        "[intrinsics]\nfocal_length_mm = 100.0\nsensor_size_mm = 35.0\n"
        f"image_resolution_x_px = {size}\nimage_resolution_y_px = {size}\n"
        "[extrinsics]\nbaseline_mm = 25.0\nfocus_distance_m = 4.25\n"
        f"[meta]\ndisp_min = {np.nanmin(lf.gt_disp) - 0.5}\ndisp_max = {np.nanmax(lf.gt_disp) + 0.5}\n")
    mask = np.zeros((size, size), np.uint8)
    mask[:, : size // 2] = 255
    iio.imwrite(folder / "mask_planes_lowres.png", mask)
    return lf


@pytest.mark.slow
def test_cli_scores_published_maps_beside_the_weights(small_weights, tmp_path, capsys):
    """--maps: a folder of smaller maps (centred) and a submission zip, scored
    in the same table, JSON and figures; --export writes depth and a PLY; a
    bad map is refused before any model loads."""
    import zipfile

    from epi_orm_keras import geometry, toolkit

    scene = tmp_path / "s"
    lf = _scored_scene(scene)
    folder = tmp_path / "teacherish"
    folder.mkdir()
    formats.write_pfm(folder / "s.pfm", lf.gt_disp[4:-4, 4:-4])        # 40x40, centred at 4
    zipped = tmp_path / "peer.zip"
    formats.write_pfm(tmp_path / "peer_s.pfm", lf.gt_disp + 0.1)
    with zipfile.ZipFile(zipped, "w") as archive:
        archive.write(tmp_path / "peer_s.pfm", "disp_maps/s.pfm")
        archive.writestr("runtimes/s.txt", "1.5\n")
    out = tmp_path / "out"
    code, stdout, err = _main(capsys, "--lf-dir", str(scene), "--weights", str(small_weights),
                              "--maps", str(folder), str(zipped), "--export", "depth",
                              "pointcloud", "--no-progress", "--out", str(out))
    assert code == 0, err
    summary = json.loads((out / "metrics.json").read_text())
    rows = {r["weights"]: r for r in summary["scenes"]}
    assert set(rows) == {small_weights.stem, "teacherish", "peer"}
    assert rows["teacherish"]["toolkit"]["mse_100"] == pytest.approx(0.0)
    assert rows["peer"]["toolkit"]["badpix_0070"] == pytest.approx(100.0)
    assert rows["peer"]["runtime_s"] == 1.5
    expected = toolkit.scene_scores(lf.gt_disp + np.float32(0.1), lf.gt_disp, "s",
                                    formats.read_parameters(scene / "parameters.cfg"),
                                    toolkit.read_masks(scene))
    assert {s.id: s.value for s in expected} == pytest.approx(rows["peer"]["toolkit"])
    assert "bumpiness_planes_100_0050" in rows["peer"]["toolkit"]
    table = (out / "table.txt").read_text()
    assert "s: the evaluation toolkit's metrics" in table and "Bumpiness Planes" in table
    for name in ("compare_s.png", "overview_s.png", "badpix_curve_s.png"):
        assert iio.imread(out / "figures" / name).shape[0] > 300, name
    disp = formats.read_pfm(out / "disp_maps" / "s.pfm")
    params = formats.read_parameters(scene / "parameters.cfg")
    np.testing.assert_allclose(formats.read_pfm(out / "depth" / "s.pfm"),
                               geometry.disparity_to_depth(disp, params), rtol=1e-6)
    assert geometry.read_ply(out / "pointclouds" / "s.ply").shape == (48 * 48, 6)
    # a map of the wrong size: refused, naming the file, before Keras loads a model
    formats.write_pfm(folder / "s.pfm", np.zeros((41, 40), np.float32))
    code, stdout, err = _main(capsys, "--lf-dir", str(scene), "--weights", str(small_weights),
                              "--maps", str(folder), "--out", str(tmp_path / "o2"))
    assert code == 2 and f"{folder / 's.pfm'}: map is 40x41, the views are 48x48" in err
    assert "precision" not in stdout and not (tmp_path / "o2").exists()
    formats.write_pfm(folder / "s.pfm", np.full((48, 48), np.nan, np.float32))
    code, _, err = _main(capsys, "--lf-dir", str(scene), "--maps", str(folder), "--out",
                         str(tmp_path / "o3"))
    assert code == 2 and "no finite disparity" in err


@pytest.mark.slow
def test_ctrl_c_during_an_evaluation_is_one_line_and_keeps_finished_scenes(small_weights,
                                                                             tmp_path):
    """SIGINT while the second of two scenes is predicted: exit 130 within
    seconds, one line, the first scene's files kept; SIGINT before any scene
    finished leaves no folder."""
    import signal
    import time

    scenes = []
    for name, size in (("first", 48), ("second", 256)):     # the second: ~16k batches of 4
        scenes.append(tmp_path / name)
        _scored_scene(tmp_path / name, size=size, seed=len(scenes))
    env = dict(os.environ, KERAS_BACKEND="tensorflow", TF_CPP_MIN_LOG_LEVEL="2")
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "epi_orm_keras.commands.evaluate",
                             "--lf-dir", *map(str, scenes), "--weights", str(small_weights),
                             "--precision", "fp32", "--batch-size", "4", "--out", str(out)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True,
                            # As from a terminal: a test worker may ignore SIGINT, and a child
                            # that inherits that ignores it too (Python's rule for SIGINT).
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 240
    while time.time() < deadline and not (out / "metrics.json").exists():
        time.sleep(0.2)
    time.sleep(0.5)
    sent = time.time()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and time.time() - sent < 10, err[-2000:]
    assert err.strip().splitlines()[-1] == f"interrupted: scenes kept in {out}: first"
    assert "Traceback" not in err
    assert (out / "disp_maps" / "first.pfm").is_file() and json.loads(
        (out / "metrics.json").read_text())["scenes"][0]["scene"] == "first"


def test_values_outside_the_scene_range_are_counted():
    from epi_orm_keras import evaluation
    from epi_orm_keras.formats import SceneParameters
    from epi_orm_keras.lightfield import LightField

    lf = LightField("x", {(4, 4): np.zeros((4, 5, 3), np.uint8)},
                    params=SceneParameters(disp_min=-1.0, disp_max=2.0))
    disp = np.zeros((4, 5), np.float32)
    disp[0, :3] = [-1.6, 2.4, 2.6]          # below by 0.6, inside the margin, above by 0.6
    disp[1, 0] = np.nan
    assert evaluation.outside_range(disp, lf) == {"pixels": 2, "share_pct": 10.0, "disp_min": -1.0,
                                                  "disp_max": 2.0, "margin": 0.5}
    assert evaluation.outside_range(disp, LightField("y", lf.views)) is None


def test_scene_model_seam_labels_its_rows(small_weights, tmp_path, capsys):
    """evaluate.main(scene_model=...): the model it returns predicts the scene,
    its row is labelled apart and its seconds count in the runtime."""
    calls = []

    def scene_model(trained, lf, batch_size, policy):
        calls.append((lf.name, policy))
        return trained, {"label": " (adapted)", "seconds": 100.0, "steps": 0}

    from epi_orm_keras.commands import evaluate as evaluate_cli

    scene = tmp_path / "s"
    _scored_scene(scene, size=40)
    code = evaluate_cli.main(["--lf-dir", str(scene), "--weights", str(small_weights),
                              "--precision", "fp32", "--no-progress", "--out",
                              str(tmp_path / "o")], scene_model=scene_model)
    assert code == 0, capsys.readouterr().err
    row = json.loads((tmp_path / "o" / "metrics.json").read_text())["scenes"][0]
    assert calls == [("s", "float32")] and row["weights"] == f"{small_weights.stem} (adapted)"
    assert row["runtime_s"] >= 100.0 and row["study"]["steps"] == 0
