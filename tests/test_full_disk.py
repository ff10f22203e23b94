"""Full disks and unwritable paths (formats.atomic_path, cache.build_cache,
run_folder.save_checkpoint): one line naming the path and the cause, no
temporary file left, earlier files intact, the process exits with its error
code. On a real small filesystem (tmpfs) where the test may mount one."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from epi_orm_keras.commands import cache as cache_command
from epi_orm_keras import cache, formats

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--synthetic", "1", "--synthetic-size", "96", "96", "--refocus", "8",
        "--texture-scenes"]


@pytest.fixture
def small_fs(tmp_path):
    """A 1 MiB tmpfs mounted under tmp_path (skips where mounting is not allowed)."""
    mount = tmp_path / "small"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({done.stderr.strip()[:120]})")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def _cli(*args, cwd=ROOT):
    env = dict(os.environ, KERAS_BACKEND="tensorflow", TF_CPP_MIN_LOG_LEVEL="2")
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


@pytest.mark.slow
def test_a_cache_build_on_a_full_disk_fails_cleanly(small_fs, tmp_path):
    """The build does not fit in 1 MiB: rc 2 (no segmentation fault), one line
    naming the cache and 'No space left', no temporary file, and an earlier
    cache of that name unchanged."""
    out = small_fs / "c.h5"
    out.write_bytes(b"earlier")
    done = _cli("-m", "epi_orm_keras.commands.cache", "build", "--out", str(out), "--data-dir",
                str(tmp_path), *TINY)
    assert done.returncode == 2, (done.returncode, done.stderr[-2000:])
    lines = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and str(out) in lines[0] and "No space left" in lines[0], done.stderr
    assert "Traceback" not in done.stderr and "Segmentation" not in done.stderr
    assert out.read_bytes() == b"earlier"
    assert formats.temp_files(out) == []


@pytest.mark.slow
def test_a_checkpoint_on_a_full_disk_names_its_path(small_fs, tmp_path, capsys):
    """train.py (in this process) with its run folder on the small filesystem
    and the cache elsewhere: a checkpoint does not fit; one line naming it,
    rc 2, no temporary file left in the run folder."""
    from epi_orm_keras.commands import train

    code = train.main(["--run-dir", str(small_fs / "run"), "--cache", str(tmp_path / "c.h5"),
                       "--data-dir", str(tmp_path), "--filters", "16", "--steps", "4",
                       "--steps-per-epoch", "2", "--checkpoint-every", "2", "--batch-size", "8",
                       "--val-pixels", "50", "--bn-batches", "1", *TINY])
    err = capsys.readouterr().err
    assert code == 2, err[-2000:]
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and str(small_fs / "run") in lines[0], err
    assert "No space left" in lines[0]
    assert not list((small_fs / "run").glob(".*.tmp"))


def test_unwritable_paths_are_refused_naming_the_path(tmp_path, capsys):
    """/proc as a cache folder: the cache CLI and train.py say which path,
    before anything is written."""
    from epi_orm_keras.commands import train

    assert cache_command.main(["build", "--out", "/proc/c16.h5", "--data-dir", str(tmp_path), *TINY]) == 2
    err = capsys.readouterr().err
    assert "/proc/c16.h5" in err and len(err.strip().splitlines()) == 1, err
    assert train.main(["--run-dir", str(tmp_path / "run"), "--cache", "/proc/c.h5",
                       "--data-dir", str(tmp_path), *TINY]) == 2
    err = capsys.readouterr().err
    assert "/proc/c.h5" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run").exists()


def test_a_killed_builds_temporary_file_is_removed_by_the_next(tmp_path, tiny_data):
    path = tmp_path / "c.h5"
    left = tmp_path / ".c.h5.abc123.tmp"          # as formats.atomic_path names them
    left.write_bytes(b"half a cache")
    lines = []
    cache.build_cache(path, tiny_data(), log=lines.append)
    assert not left.exists() and formats.temp_files(path) == []
    assert any("removing .c.h5.abc123.tmp" in line for line in lines), lines
    cache.load_cache(path, "top-first")


def test_atomic_path_keeps_the_earlier_file_on_a_failed_write(tmp_path, monkeypatch):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match=r"out\.bin: cannot write \(No space left on device\)"):
        formats.write_atomic(target, b"new")
    assert target.read_bytes() == b"old" and formats.temp_files(target) == []


_FILLS_DURING_WRITE = """
import collections, shutil, sys
shutil.disk_usage = lambda p: collections.namedtuple("U", "total used free")(1e12, 0, 1e12)
from epi_orm_keras.commands import cache
sys.exit(cache.main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_a_disk_that_fills_during_the_hdf5_write_is_a_clean_error(small_fs, tmp_path):
    """The start-up check passes (it is told the disk is empty), then HDF5's
    writes fail: rc 2, one line with 'No space left', no segfault, no
    temporary file, the earlier cache unchanged."""
    out = small_fs / "c.h5"
    out.write_bytes(b"earlier")
    done = _cli("-c", _FILLS_DURING_WRITE, "build", "--out", str(out), "--data-dir",
                str(tmp_path), *TINY)
    assert done.returncode == 2, (done.returncode, done.stderr[-2000:])
    assert done.stderr.splitlines()[-1] == (f"error: {out}: cannot write (No space left on "
                                            "device); an earlier file of that name is unchanged")
    assert "HDF5" not in done.stderr and "Traceback" not in done.stderr
    assert out.read_bytes() == b"earlier" and formats.temp_files(out) == []


_PRESET_ON_FULL_DISK = """
import sys
import epi_orm_keras
model = epi_orm_keras.load("epi_orm_hci")
try:
    model.save_to_preset(sys.argv[1])
except OSError as exc:
    print("OSError", exc.errno)
"""


@pytest.mark.slow
def test_a_preset_saved_onto_a_full_disk_raises_oserror_only(small_fs):
    """save_to_preset onto 1 MiB (the weights are 9.6 MB): an OSError, exit 0
    after it is caught (no HDF5 crash at exit), nothing left behind."""
    done = _cli("-c", _PRESET_ON_FULL_DISK, str(small_fs / "preset"))
    assert done.returncode == 0, (done.returncode, done.stderr[-2000:])
    assert done.stdout.strip().splitlines()[-1] == "OSError 28"
    assert "decrement" not in done.stderr and "HDF5" not in done.stderr
    assert list(small_fs.iterdir()) == []
