"""benchmarks/equal_learning.py: the paths it accepts, the runs' command and
the rule's verdict on hand-made logs."""

import importlib.util
from pathlib import Path

import pytest

_SPEC = importlib.util.spec_from_file_location(
    "equal_learning", Path(__file__).resolve().parents[1] / "benchmarks" / "equal_learning.py")
equal = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(equal)


def _log(folder: Path, loss: float, held_out: float, steps: int = 2000) -> None:
    folder.mkdir(parents=True)
    (folder / "log.csv").write_text(
        f"epoch,loss,val_badpix_0.07,{equal.HELD_OUT},step,seconds\n"
        f"3,{loss},50.0,{held_out},{steps},1000.0\n")
    (folder / "config.json").write_text('{"seed": 0}')


def test_paths_and_the_train_command(tmp_path):
    assert equal.parse_path("torch:bf16:on") == ("torch", "bf16", "on")
    assert equal.parse_path("tensorflow:fp32") == ("tensorflow", "fp32", "auto")
    for bad in ("torch", "torch:fp16", "mxnet:fp32", "torch:bf16:maybe", "a:b:c:d"):
        with pytest.raises(ValueError, match="expected backend:precision"):
            equal.parse_path(bad)
    command = equal.train_command(tmp_path, "torch:bf16:on", 2, 2000, None)
    flags = dict(zip(command[3::2], command[4::2]))
    assert flags["--backend"] == "torch" and flags["--jit-compile"] == "on"
    assert flags["--seed"] == "2" and flags["--steps-per-epoch"] == "500"
    assert flags["--init-weights"] == str(tmp_path / "init.keras")
    assert "--resume" not in command
    (tmp_path / "torch-bf16-on-s2").mkdir()
    (tmp_path / "torch-bf16-on-s2" / "config.json").write_text("{}")
    # Stopped before its first checkpoint: started again, not resumed.
    assert equal.train_command(tmp_path, "torch:bf16:on", 2, 2000, None)[-1] == "--overwrite"
    (tmp_path / "torch-bf16-on-s2" / "ckpt-000000500").mkdir()
    assert equal.train_command(tmp_path, "torch:bf16:on", 2, 2000, None)[-1] == "--resume"


def test_the_rule_on_hand_made_logs(tmp_path, monkeypatch):
    """Exact when both means lie inside the reference's min..max over seeds; a
    run short of its steps does not count."""
    monkeypatch.setattr(equal, "RECORD", tmp_path / "record")
    for seed, (loss, held) in enumerate([(0.30, 10.0), (0.32, 12.0), (0.31, 11.0)]):
        _log(tmp_path / f"tensorflow-fp32-s{seed}", loss, held)
        _log(tmp_path / f"tensorflow-bf16-s{seed}", loss + 0.005, held + 0.5)   # means 0.315, 11.5
        _log(tmp_path / f"torch-bf16-on-s{seed}", loss, held + 2.0)             # mean 13.0 > 12
    _log(tmp_path / "torch-fp32-on-s0", 0.31, 11.0, steps=1500)
    paths = ["tensorflow:fp32", "tensorflow:bf16", "torch:bf16:on", "torch:fp32:on"]
    rows = {line.split(" | ")[0][2:]: line for line in
            equal.report(tmp_path, paths, [0, 1, 2], 2000).splitlines()[2:]}
    assert rows["tensorflow:fp32"].endswith("| reference |")
    assert "0.3100 (0.3000-0.3200)" in rows["tensorflow:fp32"]
    assert rows["tensorflow:bf16"].endswith("| yes |")
    assert rows["torch:bf16:on"].endswith("| no |")
    assert rows["torch:fp32:on"] == "| torch:fp32:on | 0 | - | - | - |"
    equal.keep_record(tmp_path / "tensorflow-bf16-s1", 2000)
    equal.keep_record(tmp_path / "torch-fp32-on-s0", 2000)               # unfinished: not kept
    kept = tmp_path / "record" / "tensorflow-bf16-s1"
    assert (kept / "log.csv").read_text() == (tmp_path / "tensorflow-bf16-s1" / "log.csv").read_text()
    assert (kept / "config.json").is_file() and not (tmp_path / "record" / "torch-fp32-on-s0").exists()
    moved = tmp_path / "elsewhere"                       # a later session: the record counts as done
    assert equal.read_run(moved / "tensorflow-bf16-s1")["held_out"] == pytest.approx(12.5)
