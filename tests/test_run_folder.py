"""A run folder (run_folder.py): never clobbered, resumed from its newest
complete checkpoint, pruned only of its own run's checkpoints."""

import json
import shutil

import pytest


def _snapshot(run_dir):
    return {p.relative_to(run_dir).as_posix(): p.read_bytes() for p in sorted(run_dir.rglob("*"))
            if p.is_file() and p.name != "cache.h5"}


@pytest.fixture
def finished_run(tiny_run, tmp_path):
    """A copy of a 10-step run: epochs 1-2, checkpoints at steps 5 and 10."""
    source, result = tiny_run
    run = tmp_path / "run"
    shutil.copytree(source, run)
    return run, result


@pytest.mark.slow
def test_fresh_start_in_a_run_folder_is_refused(finished_run, tiny_config):
    from epi_orm_keras.run_folder import RunFolderError
    from epi_orm_keras.training import train

    run, _ = finished_run
    before = _snapshot(run)
    with pytest.raises(RunFolderError, match=r"already holds a run \(config\.json, log\.csv.*"
                                             r"pass --resume to continue it or --overwrite"):
        train(tiny_config(run, 20), log=lambda *a: None)
    assert _snapshot(run) == before                      # nothing touched


@pytest.mark.slow
def test_resume_without_a_complete_checkpoint_is_refused(finished_run, tiny_config):
    from epi_orm_keras.run_folder import RunFolderError
    from epi_orm_keras.training import train

    run, _ = finished_run
    for ckpt in run.glob("ckpt-*"):
        (ckpt / "state.json").unlink()
    before = _snapshot(run)
    with pytest.raises(RunFolderError, match=r"--resume found no complete checkpoint "
                                             r"\(ckpt-000000010: no state.json; ckpt-000000005: "
                                             r"no state.json\); pass --overwrite"):
        train(tiny_config(run, 20), resume=True, log=lambda *a: None)
    assert _snapshot(run) == before                      # log.csv and best.keras kept


@pytest.mark.slow
def test_missing_state_file_is_skipped(finished_run):
    from epi_orm_keras.run_folder import resume_point

    run, _ = finished_run
    (run / "ckpt-000000010" / "state.json").unlink()
    lines = []
    ckpt, state, _ = resume_point(run, lines.append)
    assert ckpt.name == "ckpt-000000005" and state.step == 5
    assert lines == ["--resume: skipping ckpt-000000010: no state.json",
                     "--resume: falling back to ckpt-000000005 (step 5)"]


@pytest.mark.slow
def test_overwrite_starts_a_new_run_and_keeps_the_cache(finished_run, tiny_config):
    from epi_orm_keras.training import train

    run, first = finished_run
    cache_bytes = (run / "cache.h5").read_bytes()
    lines = []
    # Zero steps: the new run starts (config, empty log) without training.
    result = train(tiny_config(run, 0), overwrite=True, log=lines.append)
    assert result["run_id"] != first["run_id"] and result["step"] == 0
    assert "--overwrite: removed 7 item(s) of the previous run in " + str(run) in lines
    assert list(run.glob("ckpt-*")) == [] and not (run / "best.keras").exists()
    assert json.loads((run / "config.json").read_text())["run_id"] == result["run_id"]
    assert (run / "cache.h5").read_bytes() == cache_bytes


@pytest.mark.slow
def test_resume_falls_back_and_prunes_only_this_run(finished_run, tiny_config):
    """Newest checkpoints that cannot serve (another run's, a damaged model
    file) are skipped, saying why; the run continues from the newest complete
    one of its own (same run id, epochs recomputed from there); pruning keeps
    this run's two newest by step number and never touches another run's."""
    from epi_orm_keras.run_folder import read_log
    from epi_orm_keras.training import train

    run, first = finished_run
    foreign = run / "ckpt-000000300"
    shutil.copytree(run / "ckpt-000000010", foreign)
    state = json.loads((foreign / "state.json").read_text())
    state.update(step=300, run_id="another-run")
    (foreign / "state.json").write_text(json.dumps(state))
    big = run / "ckpt-1000000000"           # 10 digits: sorts before ckpt-000000005 by name
    shutil.copytree(run / "ckpt-000000010", big)
    state.update(step=1_000_000_000)
    (big / "state.json").write_text(json.dumps(state))
    # This run's newest checkpoint has a damaged model file: fall back past it too.
    (run / "ckpt-000000010" / "model.keras").write_bytes(b"not a zip")
    lines = []
    result = train(tiny_config(run, 20), resume=True, log=lines.append)
    assert any("ckpt-1000000000: belongs to run another-run" in line for line in lines)
    assert any("ckpt-000000300: belongs to run another-run" in line for line in lines)
    assert any(line.startswith("--resume: skipping ckpt-000000010: ") for line in lines)
    assert "--resume: falling back to ckpt-000000005 (step 5)" in lines
    assert "resuming from ckpt-000000005 (step 5)" in lines
    assert result["step"] == 20 and result["run_id"] == first["run_id"]
    assert [int(r["epoch"]) for r in read_log(run / "log.csv")] == [0, 1, 2, 3]
    assert [int(r["step"]) for r in read_log(run / "log.csv")] == [5, 10, 15, 20]
    names = sorted(p.name for p in run.glob("ckpt-*"))
    assert names == ["ckpt-000000015", "ckpt-000000020", "ckpt-000000300", "ckpt-1000000000"]
