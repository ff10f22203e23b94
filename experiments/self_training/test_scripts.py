"""The study's scripts hold the CLIs' standard: bad arguments and files are
refused before any work, in one line naming them; outputs go where asked."""

import pytest

from experiments.self_training import pseudo_threshold, score_validation


def _code(main, argv) -> int:
    """A script's exit code, whether it returns it or argparse exits with it."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


def test_score_validation_refuses_bad_input_first(tmp_path, capsys, data_dir):
    text = tmp_path / "w.keras"
    text.write_text("not a model")
    good_out = str(tmp_path / "s.json")
    cases = [
        (["--weights", str(tmp_path / "none.keras"), "--out", good_out], "none.keras: file not found"),
        (["--weights", str(text), "--out", good_out], "w.keras: not a complete .keras file"),
        (["--weights", str(text), "--out", str(tmp_path)], "is a folder"),
        (["--weights", str(text), "--out", good_out, "--batch-size", "0"],
         "argument --batch-size: must be in 1..65536, got 0"),
        (["--weights", str(text), "--out", good_out, "--render-dirs", str(tmp_path / "r")],
         "--render-dirs .*r: folder not found"),
        (["--weights", str(text), "--out", good_out, "--data-dir", str(tmp_path / "nodata")],
         "--data-dir .*nodata: dataset folder not found"),
    ]
    import re

    for argv, message in cases:
        assert _code(score_validation.main, argv) == 2, argv
        err = capsys.readouterr().err
        assert re.search(message, err) and "Traceback" not in err, (argv, err)
        assert len(err.strip().splitlines()) == 1 or "usage:" in err
    assert not (tmp_path / "s.json").exists()
    with pytest.raises(SystemExit):            # --out is required: nothing merges into tracked files
        score_validation.main(["--weights", str(text)])


def test_pseudo_threshold_refuses_bad_input_first(tmp_path, capsys):
    assert pseudo_threshold.main(["--weights", str(tmp_path / "x.keras"),
                                  "--out", str(tmp_path / "t.json")]) == 2
    assert "x.keras: file not found" in capsys.readouterr().err
    assert _code(pseudo_threshold.main, ["--weights", str(tmp_path / "x.keras"), "--out",
                                         str(tmp_path / "t.json"), "--pixels", "-1"]) == 2
    assert "argument --pixels: must be in 0..10000000, got -1" in capsys.readouterr().err
