"""evaluate's --out and --overwrite never touch what evaluation did not write:
each refusal is checked with every input file byte for byte afterwards."""

import json
import os
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from epi_orm_keras import lightfield, locks, output_folder


def _scene(folder, size=24):
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True)
    for row, col in dict.fromkeys(lightfield.cross_views()):
        iio.imwrite(folder / lightfield.view_file_name(row, col),
                    rng.integers(0, 256, (size, size, 3), dtype=np.uint8))
    return folder


def _snapshot(*folders):
    return {p: p.read_bytes() for f in folders for p in Path(f).rglob("*") if p.is_file()}


def _evaluate(capsys, *args):
    from epi_orm_keras.commands import evaluate

    code = evaluate.main(["--precision", "fp32", "--no-progress", *args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture
def scene(tmp_path):
    return _scene(tmp_path / "parent" / "scene")


def test_out_that_is_an_input_is_refused_and_nothing_changes(scene, small_weights, capsys):
    before = _snapshot(scene.parent, small_weights.parent)
    cases = [(scene, "is an input of this evaluation"),
             (scene.parent, "holds an input of this evaluation"),
             (small_weights.parent, "holds an input of this evaluation")]
    for out, why in cases:
        code, _, err = _evaluate(capsys, "--lf-dir", str(scene), "--weights", str(small_weights),
                                 "--out", str(out), "--overwrite")
        assert code == 2 and why in err and err.count("\n") == 1, err
    assert _snapshot(scene.parent, small_weights.parent) == before


def test_symlinked_out_is_resolved_before_deciding(scene, small_weights, tmp_path, capsys):
    link = tmp_path / "link"
    link.symlink_to(scene, target_is_directory=True)
    before = _snapshot(scene)
    code, _, err = _evaluate(capsys, "--lf-dir", str(scene), "--weights", str(small_weights),
                             "--out", str(link), "--overwrite")
    assert code == 2 and f"--out {link} ({scene.resolve()}) is an input" in err
    assert _snapshot(scene) == before


def test_users_folder_is_never_emptied(scene, small_weights, tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    (mine / "data").mkdir()
    (mine / "data" / "a.csv").write_text("1,2")
    before = _snapshot(mine)
    for extra in ((), ("--overwrite",)):
        code, _, err = _evaluate(capsys, "--lf-dir", str(scene), "--weights", str(small_weights),
                                 "--out", str(mine), *extra)
        assert code == 2 and "holds files evaluate did not write (data/a.csv, thesis.tex)" in err
    assert _snapshot(mine) == before and sorted(os.listdir(mine)) == ["data", "thesis.tex"]


@pytest.mark.parametrize("where", ["cwd", "repository", "home"])
def test_cwd_repository_and_home_are_refused(where, scene, small_weights, tmp_path, capsys,
                                             monkeypatch):
    folder = tmp_path / where
    folder.mkdir()
    (folder / "keep.txt").write_text("keep")
    if where == "cwd":
        monkeypatch.chdir(folder)
        out, why = ".", "is the current directory"
    elif where == "repository":
        (folder / ".git").mkdir()
        out, why = str(folder), "is a repository root"
    else:
        monkeypatch.setenv("HOME", str(folder))
        out, why = str(folder), "is a home folder"
    before = _snapshot(folder)
    code, _, err = _evaluate(capsys, "--lf-dir", str(scene), "--weights", str(small_weights),
                             "--out", out, "--overwrite")
    assert code == 2 and why in err, err
    assert _snapshot(folder) == before


def test_claim_lists_its_files_and_overwrite_removes_only_them(tmp_path):
    out = tmp_path / "out"
    with output_folder.claim(out) as held:
        (held / "disp_maps").mkdir()
        (held / "disp_maps" / "a.pfm").write_bytes(b"x")
        (held / "table.txt").write_text("t")
    assert json.loads((out / output_folder.MARKER).read_text()) == {
        "files": ["disp_maps/a.pfm", "table.txt"]}
    with pytest.raises(output_folder.OutputFolderError, match="holds an earlier evaluation "
                                                              r"\(disp_maps/a.pfm, table.txt\)"):
        with output_folder.claim(out):
            pass
    lines = []
    with output_folder.claim(out, overwrite=True, log=lines.append) as held:
        assert sorted(os.listdir(held)) == sorted([output_folder.LOCK_FILE, output_folder.MARKER])
    assert lines == [f"--overwrite: removing the 2 files an earlier evaluation wrote in {out}"]


def test_a_second_writer_is_refused_naming_the_holder(scene, small_weights, tmp_path, capsys):
    out = tmp_path / "out"
    with output_folder.claim(out):
        code, _, err = _evaluate(capsys, "--lf-dir", str(scene), "--weights", str(small_weights),
                                 "--out", str(out))
    assert code == 2 and f"--out {out} is in use by process {os.getpid()}" in err


def test_a_run_that_writes_nothing_leaves_no_folder(tmp_path):
    out = tmp_path / "new" / "out"
    with pytest.raises(KeyboardInterrupt):
        with output_folder.claim(out):
            raise KeyboardInterrupt
    assert not out.exists()


def test_locks_error_is_an_oserror_line():
    assert issubclass(locks.LockError, OSError)
    assert issubclass(output_folder.OutputFolderError, OSError)
