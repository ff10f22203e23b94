"""Every numeric flag is bounded at parse time, sizes that decide memory or
disk are checked before work, and a GT that contradicts its scene is refused."""

import re
import shutil

import numpy as np
import pytest

from epi_orm_keras import cache, errors, formats, lightfield, memory, sources


def _exit_message(capsys, parse, argv):
    with pytest.raises(SystemExit) as raised:
        parse(argv)
    assert raised.value.code == 2
    return capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.parametrize("argv, message", [
    (["--seed", "-1"], "--seed must be >= 0, got -1"),
    (["--seed", str(2**70)], f"--seed must be <= {2**32 - 1}"),
    (["--batch-size", "1000000000"], "--batch-size must be <= 65536"),
    (["--filters", "100000"], "--filters must be <= 1024"),
    (["--synthetic-size", "100000", "100000"], "--synthetic-size must be <= 4096"),
    (["--steps", str(10**20)], "--steps must be <= 1000000000"),
    (["--lr", "500"], "--lr must be <= 100.0"),
])
def test_train_flags_are_bounded_at_parse_time(capsys, argv, message):
    from epi_orm_keras.commands import train

    assert message in _exit_message(capsys, train.parse_args, argv)


@pytest.mark.parametrize("argv, message", [
    (["--synthetic", "--synthetic-seed", "-1"], "--synthetic-seed must be >= 0, got -1"),
    (["--batch-size", "1000000000000"], "--batch-size must be <= 65536"),
])
def test_evaluate_flags_are_bounded_at_parse_time(capsys, argv, message):
    from epi_orm_keras.commands import evaluate

    assert message in _exit_message(capsys, evaluate.parse_args, argv)


def test_memory_estimates_refuse_what_does_not_fit(monkeypatch):
    monkeypatch.setattr(memory, "available_memory", lambda: 2 * 2**30)
    memory.check_batch_memory(512, 128, False, "--batch-size")          # 1.2 GiB: fits
    with pytest.raises(errors.RuntimeSettingError,
                       match=r"--batch-size 65536 with 128 filters needs about 152\.6 GiB of "
                             r"memory and 2\.0 GiB is available: lower --batch-size"):
        memory.check_batch_memory(65536, 128, False, "--batch-size")
    with pytest.raises(errors.RuntimeSettingError, match="--batch-size 512 with 128 filters"):
        memory.check_batch_memory(512, 128, True, "--batch-size")


def test_cache_size_estimate_matches_the_layout(tiny_data):
    """expected_bytes against the arrays a build writes: per level two padded
    uint8 stacks and a float32 label (HDF5 overhead aside)."""
    settings = tiny_data()
    margin = settings.margin
    h, w = settings.synthetic_size
    levels = max(settings.refocus, 1)
    level = 2 * 9 * (h + 2 * margin) * (w + 2 * margin) * 3 + 4 * h * w
    arrays = (settings.synthetic * levels + 1) * level                   # + synthetic_val
    assert arrays <= cache.expected_bytes(settings, {}) <= arrays * 1.02 + 2**20 + 1


def test_cache_build_refuses_before_writing_when_the_disk_is_too_small(tiny_data, tmp_path,
                                                                      monkeypatch):
    out = tmp_path / "c.h5"
    out.write_bytes(b"earlier")
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(cache.shutil, "disk_usage",
                        lambda path: usage._replace(free=1000))
    with pytest.raises(cache.CacheError, match=re.escape(f"{out}: ") +
                       "No space left for the cache: it needs about .* MiB and .* has 0.0 MiB "
                       "free"):
        cache.build_cache(out, tiny_data(), log=lambda *a: None)
    assert out.read_bytes() == b"earlier" and formats.temp_files(out) == []


def test_a_gt_outside_its_scenes_range_is_refused(data_dir, tmp_path):
    """cotton's GT with some bytes damaged (values up to 31.6 px where
    parameters.cfg gives -1.6 to 1.5): refused by evaluate's reader and by
    the training sources, naming the file, the range and the values."""
    scene = tmp_path / "additional" / "bust"
    shutil.copytree(data_dir / "training" / "cotton", scene)
    gt = formats.read_pfm(scene / "gt_disp_lowres.pfm")
    lightfield.read_light_field(scene)                                   # intact: read
    gt[100:104, 200:230] = 31.6
    formats.write_pfm(scene / "gt_disp_lowres.pfm", gt)
    message = (r"gt_disp_lowres.pfm: values -1.4\d to 31.6 px, but parameters.cfg gives the "
               r"range -1.6 to 1.5 \(\+-1 allowed; 120 pixels outside\)")
    with pytest.raises(formats.LightFieldError, match=message):
        lightfield.read_light_field(scene)
    with pytest.raises(cache.CacheError, match=message):
        sources.source_kind(scene)
    gt[100:104, 200:230] = 2.4                                            # inside the margin
    formats.write_pfm(scene / "gt_disp_lowres.pfm", gt)
    assert np.nanmax(lightfield.read_light_field(scene).gt_disp) == pytest.approx(2.4)


def test_durations_and_progress_lines():
    from epi_orm_keras import progress

    assert [progress.duration(s) for s in (0, 59.4, 61, 3725, 2 * 86400 + 3 * 3600 + 60)] == [
        "0s", "59s", "1m01s", "1h02m", "2d03h"]
    lines = []
    bar = progress.Progress(4, "cache: scene", log=lines.append)
    bar.update(1, "antinous (8 levels)")
    bar.update(4, "synthetic_val (validation)")
    assert re.fullmatch(r"cache: scene 1/4 antinous \(8 levels\)  elapsed \d+s  left ~\d+s",
                        lines[0])
    assert re.fullmatch(r"cache: scene 4/4 synthetic_val \(validation\)  elapsed \d+s", lines[1])


def test_evaluate_defaults_to_auto_precision_under_one_flag_name():
    from epi_orm_keras.commands import evaluate
    from epi_orm_keras.config import EvaluateConfig

    assert EvaluateConfig().precision == "auto" == evaluate.parse_args([]).precision
    assert evaluate.parse_args(["--mixed-precision", "fp32"]).precision == "fp32"
    assert evaluate.parse_args(["--precision", "bf16"]).precision == "bf16"
    from epi_orm_keras.commands import train

    assert train.parse_args(["--mixed-precision", "bf16"]).precision == "bf16"
