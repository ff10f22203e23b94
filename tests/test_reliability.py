"""One writer per run folder and cache, resume checks, name collisions, full
disks and the order of the checks (issue: reliability)."""

import errno
import json
import shutil
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from epi_orm_keras import cache, locks

_HOLD = ("import sys, time\nfrom epi_orm_keras import locks\n"
         "with locks.exclusive(sys.argv[1], 'test'):\n"
         "    print('held', flush=True)\n    time.sleep(60)\n")


@pytest.fixture
def holder():
    """Start a process that holds a lock file; yields a function path -> Popen."""
    procs = []

    def hold(path):
        proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(path)], stdout=subprocess.PIPE,
                                text=True)
        assert proc.stdout.readline().strip() == "held"
        procs.append(proc)
        return proc

    yield hold
    for proc in procs:
        proc.kill()
        proc.wait()


def test_a_second_writer_is_refused_with_the_holders_pid(tmp_path, holder, tiny_config):
    """A run folder or a cache another process holds is refused at once,
    naming that process; nothing is written; once it is gone (killed, so its
    lock file stays) the lock is taken over and the take-over is reported."""
    from epi_orm_keras.run_folder import LOCK_FILE
    from epi_orm_keras.training import train

    run = tmp_path / "run"
    pid = holder(run / LOCK_FILE).pid
    start = time.perf_counter()
    with pytest.raises(locks.LockError, match=f"run folder {run} is in use by process {pid}"):
        train(tiny_config(run, 5), log=lambda *a: None, verbose=0)
    assert time.perf_counter() - start < 10
    assert sorted(p.name for p in run.iterdir()) == [LOCK_FILE]

    target = tmp_path / "c.h5"
    lock = tmp_path / ".c.h5.lock"
    proc = holder(lock)
    settings = tiny_config(run, 5).data
    with pytest.raises(locks.LockError, match=f"cache {target} is in use by process {proc.pid}"):
        cache.build_cache(target, settings, log=lambda *a: None)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".c.h5.lock", "run"]

    proc.kill()
    proc.wait()
    assert lock.read_text() == str(proc.pid)      # killed: its lock file stays, unlocked
    lines = []
    with locks.exclusive(lock, "cache x", lines.append):
        assert lock.read_text() == str(__import__("os").getpid())
    assert lines == [f"cache x: stale lock of process {proc.pid} (no longer running) taken over"]


def test_a_cache_with_constant_arrays_is_refused_whatever_its_checksums(tmp_path, tiny_config):
    settings = tiny_config(tmp_path / "run", 5).data
    path = cache.build_cache(tmp_path / "c.h5", settings, log=lambda *a: None)
    cache.load_cache(path, "top-first")
    with h5py.File(path, "r+") as f:
        level = f["train/synthetic_1000/00"]
        data = np.zeros(level["rows"].shape, np.uint8)
        del level["rows"]
        level.create_dataset("rows", data=data, **cache.CHECKSUMMED)
    with pytest.raises(cache.CacheError, match=r"train/synthetic_1000: every value of rows is 0"):
        cache.load_cache(path, "top-first")


def test_a_full_disk_leaves_no_temp_file_and_the_old_cache(tmp_path, monkeypatch, tiny_config):
    settings = tiny_config(tmp_path / "run", 5).data
    path = cache.build_cache(tmp_path / "c.h5", settings, log=lambda *a: None)
    before = path.read_bytes()

    def full(tmp, *args):
        with h5py.File(tmp, "w") as f:
            f.create_dataset("x", data=np.zeros(1000))
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(cache, "_write_cache", full)
    with pytest.raises(cache.CacheError, match=r"c.h5: cannot write \(No space left on "
                                               r"device\); an earlier file of that name is "
                                               r"unchanged$"):
        cache.build_cache(path, settings, log=lambda *a: None)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [".c.h5.lock", "c.h5"]
    with pytest.raises(cache.CacheError, match="is a folder; the cache is a file path"):
        cache.build_cache(tmp_path, settings)


@pytest.mark.slow
def test_resume_checks(tiny_run, tmp_path, tiny_config, tiny_model):
    """config.json is held to the flags' rules; a folder with checkpoints but
    no config.json, a changed architecture or data, and --steps below the
    checkpoint are refused before anything is written."""
    from epi_orm_keras.run_folder import RunFolderError, read_run_config
    from epi_orm_keras.training import TrainConfigError, train

    run = tmp_path / "run"
    shutil.copytree(tiny_run[0], run)
    saved = json.loads((run / "config.json").read_text())
    snapshot = {p.name: p.stat().st_mtime_ns for p in run.iterdir()}
    quiet = dict(log=lambda *a: None, verbose=0)

    (run / "config.json").write_text(json.dumps({**saved, "lr": -1.0}))
    with pytest.raises(TrainConfigError, match=r"config.json: TrainConfig.lr must be > 0, got -1.0"):
        read_run_config(run)
    (run / "config.json").write_text(json.dumps({**saved, "steps_per_epoch": "fifty"}))
    with pytest.raises(TrainConfigError, match="steps_per_epoch must be int, got 'fifty'"):
        read_run_config(run)
    (run / "config.json").unlink()
    with pytest.raises(RunFolderError, match="holds checkpoints but no config.json"):
        train(tiny_config(run, 20), resume=True, **quiet)
    (run / "config.json").write_text(json.dumps(saved))
    with pytest.raises(TrainConfigError, match=r"keeps its architecture and training data; these "
                                               r"differ from its config.json: model.filters"):
        train(tiny_config(run, 20, model=tiny_model(filters=16)), resume=True, **quiet)
    with pytest.raises(TrainConfigError, match=r"checkpoint is at step 10; --steps 5 would train"):
        train(tiny_config(run, 5), resume=True, **quiet)
    snapshot["config.json"] = (run / "config.json").stat().st_mtime_ns
    assert {p.name: p.stat().st_mtime_ns for p in run.iterdir() if p.name != ".lock"} == \
        {k: v for k, v in snapshot.items() if k != ".lock"}


@pytest.mark.slow
def test_divergence_stops_before_pruning_good_checkpoints(tiny_run, tmp_path, tiny_config):
    """A resumed run at a huge rate diverges: it stops without saving, so the
    good checkpoints and last.keras stay as they were."""
    from epi_orm_keras.training import train

    run = tmp_path / "run"
    shutil.copytree(tiny_run[0], run)
    before = {p.name: p.stat().st_mtime_ns for p in run.glob("ckpt-*")}
    last = (run / "last.keras").read_bytes()
    lines = []
    train(tiny_config(run, 40, lr=30.0), resume=True, log=lines.append, verbose=0)
    assert any("diverged; stopping without saving" in line for line in lines), lines
    assert {p.name: p.stat().st_mtime_ns for p in run.glob("ckpt-*")} == before
    assert (run / "last.keras").read_bytes() == last


def test_flag_checks_come_before_the_cache_build(tmp_path, tiny_config):
    from epi_orm_keras.training import TrainConfig, TrainConfigError, train

    cfg = tiny_config(tmp_path / "run", 5, monitor="val_nothing_badpix_0.07")
    start = time.perf_counter()
    with pytest.raises(TrainConfigError, match="monitor 'val_nothing_badpix_0.07' is not a "
                                               "validation score"):
        train(cfg, log=lambda *a: None)
    assert time.perf_counter() - start < 10
    assert not (tmp_path / "run" / "cache.h5").exists()
    with pytest.raises(TrainConfigError, match=r"lr_final \(0.01\) must not exceed lr"):
        TrainConfig(lr=1e-3, lr_schedule="cosine", lr_final=1e-2)


def test_evaluate_refuses_two_scenes_of_one_name_before_predicting(tmp_path, data_dir):
    from epi_orm_keras.commands import evaluate

    a, b = tmp_path / "a" / "greek", tmp_path / "b" / "greek"
    for folder in (a, b):
        shutil.copytree(data_dir / "additional" / "greek", folder)
    rc = evaluate.main(["--lf-dir", str(a), str(b), "--out", str(tmp_path / "out")])
    assert rc == 2
    assert not (tmp_path / "out" / "disp_maps").exists()


def test_metrics_json_is_strict_json(tmp_path):
    from epi_orm_keras.evaluation import SceneResult
    from epi_orm_keras.reports import write_metrics

    figures = {"badpix_0.07": 1.5, "badpix_0.03": 2.0, "badpix_0.01": 3.0, "mse_x100": 0.5}
    write_metrics([SceneResult("s", metrics=figures,
                               masks={"empty": {"badpix_0.07": float("nan")}})], tmp_path / "m.json")
    text = (tmp_path / "m.json").read_text()
    assert json.loads(text, parse_constant=lambda c: pytest.fail(c))["scenes"][0]["masks"] == \
        {"empty": {"badpix_0.07": None}}


def test_a_full_disk_on_an_output_is_one_line_and_keeps_the_old_file(tmp_path, monkeypatch):
    import os

    from epi_orm_keras import formats

    target = tmp_path / "table.txt"
    target.write_text("old")

    def full(fd):          # where a full disk shows when the data reach it
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError) as caught:
        formats.write_atomic(target, b"new" * 10_000)
    assert caught.value.strerror == (f"{target}: cannot write (No space left on device); an "
                                     "earlier file of that name is unchanged")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == [
        "table.txt"]
