"""The study's scripts hold the CLIs' standard: bad arguments and files are
refused before any work, in one line naming them; outputs go where asked."""

import pytest

from experiments.self_training import pseudo_threshold, score_validation


def test_score_validation_refuses_bad_input_first(tmp_path, capsys, data_dir):
    text = tmp_path / "w.keras"
    text.write_text("not a model")
    good_out = str(tmp_path / "s.json")
    cases = [
        (["--weights", str(tmp_path / "none.keras"), "--out", good_out], "none.keras: file not found"),
        (["--weights", str(text), "--out", good_out], "w.keras: not a complete .keras file"),
        (["--weights", str(text), "--out", str(tmp_path)], "is a folder"),
        (["--weights", str(text), "--out", good_out, "--batch-size", "0"], "--batch-size must be >= 1"),
        (["--weights", str(text), "--out", good_out, "--render-dirs", str(tmp_path / "r")],
         "--render-dirs .*r: folder not found"),
        (["--weights", str(text), "--out", good_out, "--data-dir", str(tmp_path / "nodata")],
         "--data-dir .*nodata: dataset folder not found"),
    ]
    import re

    for argv, message in cases:
        assert score_validation.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert re.search(message, err) and "Traceback" not in err, (argv, err)
        assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s.json").exists()
    with pytest.raises(SystemExit):            # --out is required: nothing merges into tracked files
        score_validation.main(["--weights", str(text)])


def test_pseudo_threshold_refuses_bad_input_first(tmp_path, capsys):
    assert pseudo_threshold.main(["--weights", str(tmp_path / "x.keras"),
                                  "--out", str(tmp_path / "t.json")]) == 2
    assert "x.keras: file not found" in capsys.readouterr().err
    assert pseudo_threshold.main(["--weights", str(tmp_path / "x.keras"), "--out",
                                  str(tmp_path / "t.json"), "--pixels", "-1"]) == 2
    assert "--pixels must be >= 0" in capsys.readouterr().err
