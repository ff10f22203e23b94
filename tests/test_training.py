"""Training through model.fit: learning, callbacks, checkpoints, resume, signals."""

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from epi_orm_keras import cache
from epi_orm_keras.config import ModelConfig
from epi_orm_keras.run_folder import read_checkpoint_state

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
def test_epoch_segments():
    from epi_orm_keras.training import epoch_segments

    assert epoch_segments(0, 60, 20) == [(0, 3, 20)]
    assert epoch_segments(25, 60, 20) == [(1, 1, 15), (2, 1, 20)]
    assert epoch_segments(25, 100, 20) == [(1, 1, 15), (2, 3, 20)]
    assert epoch_segments(0, 50, 20) == [(0, 2, 20), (2, 1, 10)]
    assert epoch_segments(60, 60, 20) == []


def test_train_config_round_trip_and_flags(tiny_data, tiny_model):
    """config.json -> TrainConfig -> config.json; train.py's flags and their
    defaults come from the dataclass fields."""
    from epi_orm_keras.commands import train as train_cli
    from epi_orm_keras.training import TrainConfig

    cfg = TrainConfig(lr=3e-4, data=tiny_data(val_scenes=("synthetic", "antinous")),
                      model=tiny_model(filters=8, use_orm=False))
    again = TrainConfig.from_dict(json.loads(json.dumps({"run_id": "x", **cfg.to_dict()})))
    assert again == cfg
    help_text = train_cli.build_parser().format_help()
    for flag, default in (("--steps-per-epoch", "5000"), ("--lr", "0.0001"), ("--refocus", "8"),
                          ("--batch-size", "128"), ("--bn-batches", "100"),
                          ("--synthetic-size", "512 512"), ("--checkpoint-every", "500")):
        assert flag in help_text and f"(default: {default})" in help_text, flag
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):   # --help: a screen
        train_cli.build_parser().parse_args(["--help"])
    short = out.getvalue()
    assert len(short.splitlines()) <= 60 and "--checkpoint-every" not in short
    assert "--steps " in short and "--help-all" in short and "epi-orm-train --run-dir" in short
    args = train_cli.parse_args(["--lr", "2e-4", "--synthetic", "3", "--no-orm", "--filters", "8"])
    resolved = train_cli.resolve_config(args)
    assert resolved.lr == 2e-4 and resolved.data.synthetic == 3 and resolved.epochs == 150
    assert resolved.model == ModelConfig(filters=8, use_orm=False)
    shallow = train_cli.resolve_config(train_cli.parse_args(["--mid-blocks", "1",
                                                             "--res-blocks", "0"]))
    assert shallow.model.patch_width == shallow.data.patch_width == 2 * (4 + 1 + 0) + 3


@pytest.mark.slow
def test_small_model_learns_and_user_callbacks_see_validation(tmp_path, tiny_data, tiny_model):
    import keras

    from epi_orm_keras.model import build_model
    from epi_orm_keras.run_folder import read_log
    from epi_orm_keras.training import TrainConfig, train
    from epi_orm_keras.validation import validation_logs, validation_pixels

    class Record(keras.callbacks.Callback):
        def __init__(self):
            super().__init__()
            self.epochs = []

        def on_epoch_end(self, epoch, logs=None):
            self.epochs.append((epoch, dict(logs)))

    model_cfg = tiny_model(filters=16)
    cfg = TrainConfig(run_dir=str(tmp_path / "run"), epochs=2, steps_per_epoch=50,
                      batch_size=64, lr=1e-3, val_pixels=1024, checkpoint_every=1000, bn_batches=3,
                      model=model_cfg, data=tiny_data(synthetic=3, synthetic_size=(96, 96)))
    record = Record()
    result = train(cfg, log=lambda *a: None, callbacks=[record], verbose=0)
    # The untrained model of the same seed, on the same validation pixels.
    keras.utils.set_random_seed(cfg.seed)
    initial = build_model(model_cfg)
    loaded = cache.load_cache(tmp_path / "run" / "cache.h5", "top-first")
    val = loaded.val
    picks = validation_pixels(val, cfg.val_pixels, 15, cfg.seed)
    before = validation_logs(initial, picks)["val_mae"]
    after = result["history"][-1]["val_mae"]
    assert after <= 0.7 * before, (before, after)
    assert [e for e, _ in record.epochs] == [0, 1]
    assert record.epochs[-1][1]["val_mae"] == after and record.epochs[-1][1]["step"] == 100
    run = tmp_path / "run"
    for name in ("best.keras", "last.keras", "config.json", "log.csv", "progress.png"):
        assert (run / name).is_file(), name
    rows = read_log(run / "log.csv")
    assert [int(r["epoch"]) for r in rows] == [0, 1] and [int(r["step"]) for r in rows] == [50, 100]
    assert float(rows[-1]["val_mae"]) == pytest.approx(after)
    saved = json.loads((run / "config.json").read_text())
    assert saved["lr"] == 1e-3 and saved["model"]["filters"] == 16
    assert saved["plan"]["backend"] == keras.backend.backend()     # the choice was auto
    assert saved["plan"]["reasons"]["backend"] == "Keras is already imported with it"
    best = keras.saving.load_model(run / "best.keras")
    assert type(best).__name__ == "EPIORM" and best.model_config == model_cfg
    assert validation_logs(best, picks)["val_badpix_0.07"] == pytest.approx(result["best_badpix"])


SHALLOW = ("--filters", "4", "--mid-blocks", "1", "--res-blocks", "1")
"""The tests' network on the command line (conftest.TINY_MODEL): traced in half the time."""


def _train_cmd(run_dir, *extra):
    return [sys.executable, str(ROOT / "train.py"), "--run-dir", str(run_dir), *SHALLOW,
            "--synthetic", "1", "--synthetic-size", "64", "64", "--refocus", "2",
            "--data-dir", str(_empty_data_dir(run_dir)),
            "--steps", "60", "--steps-per-epoch", "20", "--checkpoint-every", "10",
            "--val-pixels", "200", "--batch-size", "16", "--bn-batches", "2", *extra]


def _empty_data_dir(run_dir) -> Path:
    """A dataset folder without scenes: synthetic training only, no warnings."""
    folder = Path(run_dir).parent / "no_scenes"
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _env():
    return dict(os.environ, KERAS_BACKEND="tensorflow", TF_CPP_MIN_LOG_LEVEL="2",
                PYTHONPATH=str(ROOT))


def _weights(path):
    import keras

    return [np.asarray(w) for w in keras.saving.load_model(path).weights]


@pytest.mark.slow
def test_sigkill_mid_epoch_and_resume_equals_an_uninterrupted_run(tmp_path):
    """kill -9 in epoch 2, --resume: the run continues from the newest
    checkpoint (at most --checkpoint-every steps lost), with the same batch
    stream, and ends with the weights of a run that was never interrupted.
    Meanwhile a second train.py on the uninterrupted run's folder is refused."""
    from epi_orm_keras.run_folder import LOCK_FILE, read_log

    run, whole = tmp_path / "killed" / "run", tmp_path / "whole" / "run"
    reference = subprocess.Popen(_train_cmd(whole), env=_env(), stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE, text=True)
    proc = subprocess.Popen(_train_cmd(run), env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    # One writer per run folder: a second train.py on the reference's folder is
    # refused at once, naming it; the reference goes on unharmed (checked below).
    lock = whole / LOCK_FILE
    deadline = time.time() + 120
    while time.time() < deadline and not (lock.is_file() and lock.read_text() == str(reference.pid)):
        time.sleep(0.02)
    import io

    from epi_orm_keras.commands import train as train_cli

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert train_cli.main(_train_cmd(whole)[2:]) == 2        # in this process: no start-up
    assert f"run folder {whole} is in use by process {reference.pid}" in err.getvalue()
    deadline = time.time() + 240
    try:
        while time.time() < deadline:
            steps = [int(p.name.split("-")[1]) for p in run.glob("ckpt-*")
                     if (p / "state.json").exists()]
            if steps and max(steps) > 25:
                break
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    killed_at = max(int(p.name.split("-")[1]) for p in run.glob("ckpt-*"))
    assert killed_at == 30                    # in epoch 2, its one mid-epoch checkpoint
    done = subprocess.run(_train_cmd(run, "--resume"), env=_env(), capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"resuming from ckpt-{killed_at:09d}" in done.stdout
    # Redirected, train.py prints one line per epoch (the validation's) and no
    # Keras progress lines: epochs 2 and 3 here.
    assert [line.split()[:4] for line in done.stdout.splitlines()
            if line.startswith("epoch ")] == [["epoch", "2/3", "step", "40/60"],
                                              ["epoch", "3/3", "step", "60/60"]]
    assert "Epoch 3/" not in done.stdout and "━" not in done.stdout
    rows = read_log(run / "log.csv")
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2]
    assert [int(r["step"]) for r in rows] == [20, 40, 60]
    state = read_checkpoint_state(max(run.glob("ckpt-*")))
    assert state.step == 60 and state.epochs_done == 3

    _, err = reference.communicate(timeout=300)
    assert reference.returncode == 0, err[-2000:]
    cache.load_cache(whole / "cache.h5", "top-first")                 # the first writer's cache is intact
    resumed, uninterrupted = _weights(run / "last.keras"), _weights(whole / "last.keras")
    for a, b in zip(resumed, uninterrupted):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    # The epoch-2 row of the resumed run averages all 20 of its steps, as the
    # uninterrupted run's does.
    ref_rows = read_log(whole / "log.csv")
    assert float(rows[1]["loss"]) == pytest.approx(float(ref_rows[1]["loss"]), rel=1e-4)


@pytest.mark.slow
def test_sigint_stops_with_a_checkpoint_at_that_step(tmp_path, capsys):
    """Ctrl-C (SIGINT, sent to this process once epoch 1 is saved): train.py
    stops at the end of the current step with a checkpoint of it, exit code 130."""
    import threading

    from epi_orm_keras.commands import train as train_cli

    run = tmp_path / "run"
    cmd = _train_cmd(run)[2:]
    cmd[cmd.index("--checkpoint-every") + 1] = "1000"   # only the interrupt writes one mid-epoch

    def interrupt():
        deadline = time.time() + 240
        # Epoch 1 finished (progress.png is its last file), then into epoch 2's steps.
        while time.time() < deadline and not (run / "progress.png").is_file():
            time.sleep(0.01)
        time.sleep(0.2)
        os.kill(os.getpid(), signal.SIGINT)

    sender = threading.Thread(target=interrupt, daemon=True)
    sender.start()
    assert train_cli.main(cmd) == 130
    sender.join(timeout=10)
    assert "SIGINT at step" in capsys.readouterr().out
    steps = sorted(int(p.name.split("-")[1]) for p in run.glob("ckpt-*"))
    assert steps and 20 < steps[-1] < 60
    state = read_checkpoint_state(run / f"ckpt-{steps[-1]:09d}")
    assert state.step == steps[-1] and state.epochs_done == 1
    assert 0 < state.epoch_loss_count == steps[-1] - 20
    assert (run / "last.keras").is_file()


@pytest.mark.slow
def test_distribute_matches_single_device(tmp_path):
    """Two replicas (a subprocess: the CPU is split before TensorFlow starts)
    against one (train.py's main in this process), same arguments."""
    from epi_orm_keras.commands import train as train_cli
    from epi_orm_keras.run_folder import read_log

    runs = {name: tmp_path / name / "run" for name in ("one", "two")}
    cmds = {name: _train_cmd(run, *extra) for (name, run), extra in
            zip(runs.items(), ((), ("--distribute",)))}
    cmds["two"][1:2] = [str(HERE / "split_cpu_train.py"), "2"]
    for cmd in cmds.values():
        cmd[cmd.index("--steps") + 1] = "10"
        cmd[cmd.index("--steps-per-epoch") + 1] = "10"
        cmd += ["--precision", "fp32"]   # bf16's rounding, not the replicas, would set the gap
    # The two-replica run in a subprocess, beside the single-device one in this process.
    # One thread per op: the replicas' collectives wait on each other, and with
    # the cores shared (the other test worker) oversubscribed pools stall them.
    two = subprocess.Popen(cmds["two"], env=dict(_env(), TF_NUM_INTRAOP_THREADS="1"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    with contextlib.redirect_stdout(open(os.devnull, "w")):
        assert train_cli.main(cmds["one"][2:]) == 0
    stdout, stderr = two.communicate(timeout=300)
    assert two.returncode == 0, stderr[-3000:]
    assert "distribute: MirroredStrategy over 2 devices" in stdout, stdout[-2000:]
    losses = {name: float(read_log(run / "log.csv")[0]["loss"]) for name, run in runs.items()}
    assert losses["two"] == pytest.approx(losses["one"], rel=0.05), losses


@pytest.mark.slow
def test_freeze_bn_keeps_the_file_statistics_and_resumes(tiny_run, tmp_path, tiny_config):
    """--freeze-bn: fine-tuning from a file trains the convolutions while every
    BN layer keeps the file's scale, offset and statistics (no precise BN), in
    checkpoints and after a resume with the optimizer state; it needs a file."""
    import keras

    from epi_orm_keras.model import batch_norm_layers
    from epi_orm_keras.training import TrainConfigError, train

    start = tiny_run[0] / "last.keras"
    source = keras.saving.load_model(start)
    bn_before = {layer.name: [np.asarray(w) for w in layer.weights]
                 for layer in batch_norm_layers(source)}
    run = tmp_path / "frozen"
    cfg = tiny_config(run, 5, init_weights=str(start), freeze_bn=True,
                      cache=str(tiny_run[0] / "cache.h5"))
    lines = []
    train(cfg, log=lines.append, verbose=0)
    weighted = [layer for layer in source.layers if layer.weights]
    values = sum(int(np.prod(w.shape)) for layer in weighted for w in layer.weights)
    assert (f"--init-weights {start}: loaded all {len(weighted)} weighted layers "
            f"({values:,} values, BN statistics included)") in lines
    train(tiny_config(run, 10, init_weights=str(start), freeze_bn=True,
                      cache=str(tiny_run[0] / "cache.h5")),
          resume=True, log=lambda *a: None, verbose=0)
    for name in ("ckpt-000000005", "ckpt-000000010"):
        model = keras.saving.load_model(run / name / "model.keras")
        state = read_checkpoint_state(run / name)
        assert state.step == int(name[-2:])
        for layer in batch_norm_layers(model):
            assert not layer.trainable
            for got, want in zip(layer.weights, bn_before[layer.name]):
                np.testing.assert_array_equal(np.asarray(got), want, err_msg=layer.name)
        moved = np.abs(np.asarray(model.get_layer("S3_c21").kernel)
                       - np.asarray(source.get_layer("S3_c21").kernel)).max()
        assert moved > 1e-5, name
        assert model.optimizer.iterations.numpy() == state.step
    # RMSprop holds one accumulator per trainable variable: none for BN's scale and offset.
    assert len(source.optimizer.variables) - len(model.optimizer.variables) == 2 * len(bn_before)
    assert json.loads((run / "config.json").read_text())["freeze_bn"] is True
    with pytest.raises(TrainConfigError, match="freeze_bn .* needs init_weights"):
        tiny_config(tmp_path / "x", 5, freeze_bn=True)


@pytest.mark.slow
def test_warmup_cosine_schedule_values_and_resume(tmp_path, tiny_data, tiny_model):
    """The warm-up + cosine schedule (Keras' CosineDecay) against hand-computed
    rates; a cosine run's log.csv holds
    the scheduled rate at each epoch end, a resume continues the schedule from
    the optimizer's restored step (and --steps stretches it), and a constant
    --lr cannot silently replace a schedule."""
    import math

    import keras

    from epi_orm_keras.commands import train as train_cli
    from epi_orm_keras.run_folder import read_log
    from epi_orm_keras.optimizer import learning_rate_of
    from epi_orm_keras.training import TrainConfig, TrainConfigError, train

    schedule = learning_rate_of(TrainConfig(lr=1e-3, lr_final=1e-5, lr_schedule="cosine",
                                            lr_warmup=4, total_steps=20))
    expected = {0: 0.0, 3: 0.75e-3, 4: 1e-3, 12: 1e-5 + 0.5 * (1e-3 - 1e-5), 20: 1e-5, 25: 1e-5}
    for step, value in expected.items():
        assert float(keras.ops.convert_to_numpy(schedule(step))) == pytest.approx(value, rel=1e-5,
                                                                                   abs=1e-12)
    plain = learning_rate_of(TrainConfig(lr=1e-3, lr_final=1e-5, lr_schedule="cosine",
                                         total_steps=20))
    assert float(keras.ops.convert_to_numpy(plain(0))) == pytest.approx(1e-3)
    assert float(keras.ops.convert_to_numpy(plain(10))) == pytest.approx(1e-5 + 0.5 * (1e-3 - 1e-5))
    with pytest.raises(TrainConfigError, match=r"lr_warmup \(20\) must be below the run's steps"):
        learning_rate_of(TrainConfig(lr_schedule="cosine", lr_warmup=20, total_steps=20))

    run = tmp_path / "run"
    cfg = TrainConfig(run_dir=str(run), total_steps=10, steps_per_epoch=5, batch_size=8,
                      lr=1e-3, lr_schedule="cosine", lr_warmup=2, lr_final=1e-5, val_pixels=50,
                      checkpoint_every=5, bn_batches=0, model=tiny_model(),
                      data=tiny_data())
    train(cfg, log=lambda *x: None, verbose=0)

    def cosine(step, total):      # the rate after `step` optimizer updates
        return 1e-5 + 0.5 * (1e-3 - 1e-5) * (1 + math.cos(math.pi * (step - 2) / (total - 2)))

    lrs = [float(r["lr"]) for r in read_log(run / "log.csv")]
    assert lrs == pytest.approx([cosine(5, 10), 1e-5], rel=1e-4)
    resumed = train_cli.resolve_config(train_cli.parse_args(
        ["--run-dir", str(run), "--resume", "--steps", "15"]))
    assert resumed.lr_schedule == "cosine" and resumed.lr_warmup == 2
    lines = []
    train(resumed, resume=True, log=lines.append, verbose=0)
    assert any("(cosine schedule) from step 10" in line for line in lines), lines
    lrs = [float(r["lr"]) for r in read_log(run / "log.csv")]
    assert lrs == pytest.approx([cosine(5, 10), 1e-5, 1e-5], rel=1e-4)
    model = keras.saving.load_model(max(run.glob("ckpt-*")) / "model.keras")
    assert int(keras.ops.convert_to_numpy(model.optimizer.iterations)) == 15
    assert model.optimizer.get_config()["learning_rate"]["class_name"] == "CosineDecay"
    with pytest.raises(TrainConfigError, match="resumes with --lr-schedule cosine"):
        train(TrainConfig(**{**resumed.__dict__, "lr_schedule": "constant", "total_steps": 20}),
              resume=True, log=lambda *x: None, verbose=0)


@pytest.mark.slow
def test_init_weights_bf16_and_a_nan_loss_stop(tmp_path, tiny_data, tiny_model):
    """--init-weights copies a .keras model's weights in before the first step;
    a library caller asking for bf16 trains in bf16 (the model's dtype policy,
    saved with it; the global policy is left as it is);
    a NaN loss stops the run (TerminateOnNaN) and no NaN model is saved; a
    backend other than the running one is refused."""
    import keras

    from epi_orm_keras.model import build_model
    from epi_orm_keras.run_folder import checkpoints_by_step
    from epi_orm_keras.training import TrainConfig, TrainConfigError, train

    keras.utils.set_random_seed(5)
    start = build_model(tiny_model())
    start.save(tmp_path / "start.keras")

    class Probe(keras.callbacks.Callback):
        def on_train_begin(self, logs=None):
            self.initial = [np.asarray(w) for w in self.model.weights]

        def on_train_batch_end(self, batch, logs=None):
            if batch == 1:                     # after step 2: poison the output layer
                layer = self.model.get_layer("loss_output")
                layer.kernel.assign(np.full(layer.kernel.shape, np.nan, np.float32))

    probe = Probe()
    cfg = TrainConfig(run_dir=str(tmp_path / "run"), total_steps=10, steps_per_epoch=10,
                      batch_size=8, val_pixels=20, bn_batches=1, checkpoint_every=2,
                      init_weights=str(tmp_path / "start.keras"), model=tiny_model(),
                      precision="bf16", data=tiny_data())
    lines = []
    result = train(cfg, log=lines.append, callbacks=[probe], verbose=0)
    assert keras.config.dtype_policy().name == "float32"        # the model's, not global
    saved = keras.saving.load_model(tmp_path / "run" / "ckpt-000000002" / "model.keras")
    assert saved.policy == "mixed_bfloat16" and saved.get_layer("S3_c21").compute_dtype == "bfloat16"
    assert saved.get_layer("loss_output").compute_dtype == "float32"
    for got, want in zip(probe.initial, start.weights):
        np.testing.assert_array_equal(got, np.asarray(want))
    assert result["step"] == 3 and not result["interrupted"] and result["best_badpix"] is None
    assert [p.name for p in checkpoints_by_step(tmp_path / "run")] == ["ckpt-000000002"]
    assert any(line.startswith("epoch 1: loss nan: not saved") for line in lines), lines
    assert all(np.isfinite(np.asarray(w)).all() for w in saved.weights)
    assert not (tmp_path / "run" / "last.keras").exists()
    with pytest.raises(TrainConfigError, match=r"TrainConfig.backend must be one of \['tensorflow', "
                                               r"'jax', 'torch', 'auto'\], got 'not-this-one'"):
        TrainConfig(run_dir=str(tmp_path / "r2"), backend="not-this-one")
    other = "jax" if keras.backend.backend() != "jax" else "tensorflow"
    with pytest.raises(TrainConfigError, match=f"TrainConfig.backend is '{other}' but Keras"):
        train(TrainConfig(run_dir=str(tmp_path / "r2"), backend=other))


def test_removed_options_read_off_and_refused_on():
    """config.json and state.json of a version with the removed options: off
    they read as if they never were; on they are refused naming the option."""
    from epi_orm_keras.config import REMOVED_OPTIONS, TrainConfig, TrainConfigError
    from epi_orm_keras.run_folder import RunFolderError, RunState

    values = TrainConfig().to_dict()
    values["ema_momentum"], values["data"]["label_edge_px"] = 0.0, 0
    assert TrainConfig.from_dict(values) == TrainConfig()
    for key, where in (("ema_momentum", values), ("label_edge_px", values["data"])):
        where[key] = 2
        with pytest.raises(TrainConfigError, match=f"{key} is " + REMOVED_OPTIONS[key][:20]):
            TrainConfig.from_dict(values)
        where[key] = 0
    assert RunState.from_dict({"step": 3, "ema_in_model": False}) == RunState(step=3)
    with pytest.raises(RunFolderError, match="the weight average of --ema-momentum"):
        RunState.from_dict({"step": 3, "ema_in_model": True})


@pytest.mark.slow
def test_readme_python_example_runs_shrunk(tmp_path, tiny_data, tiny_model):
    """README's Python example as written (EarlyStopping on val_badpix_0.07
    with mode="min"), on the tiny data: it trains to the end and the
    callback saw the validation score."""
    import re

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    code = next(block for block in re.findall(r"```python\n(.*?)```", readme, re.S)
                if "TrainConfig(" in block)
    code = code.replace('TrainConfig(run_dir="runs/mine", total_steps=2000, steps_per_epoch=500,',
                        f'TrainConfig(run_dir={str(tmp_path / "mine")!r}, total_steps=4, '
                        'steps_per_epoch=2, batch_size=8, val_pixels=50, bn_batches=1,')
    code = code.replace('data=CacheSettings(data_dir=os.environ["EPI_ORM_DATA"], synthetic=8),',
                        'data=TINY,')
    code = code.replace("model=ModelConfig())", "model=TINY_MODEL)")
    assert "TINY_MODEL" in code and "total_steps=4" in code, code
    scope = {"TINY": tiny_data(), "TINY_MODEL": tiny_model()}
    exec(compile(code, "README.md", "exec"), scope)
    assert scope["result"]["step"] == 4
    assert all("val_badpix_0.07" in logs for logs in scope["result"]["history"])


@pytest.mark.slow
def test_sigint_during_the_epoch_end_work_stops_at_once_and_resumes(tmp_path):
    """Ctrl-C while the epoch's BN statistics are recomputed (made long here):
    the process ends within seconds, exit code 130, and --resume continues
    from the epoch's last step to the end."""
    run = tmp_path / "run"
    cmd = _train_cmd(run, "--bn-batches", "5000")
    cmd[cmd.index("--steps") + 1] = "40"
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    boundary = run / "ckpt-000000020" / "state.json"
    deadline = time.time() + 240
    while time.time() < deadline and not boundary.is_file() and proc.poll() is None:
        time.sleep(0.05)
    assert boundary.is_file(), proc.communicate()[1][-2000:]
    time.sleep(1.0)                                   # inside the 5,000 BN batches
    import threading

    answered = {}

    def read():
        for line in proc.stdout:
            answered.setdefault("lines", []).append(line)
            if "SIGINT during the epoch-end validation: stopping" in line:
                answered["at"] = time.time()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    sent = time.time()
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    reader.join(timeout=10)
    stdout = "".join(answered.get("lines", []))
    assert proc.returncode == 130, proc.stderr.read()[-2000:]
    assert "at" in answered and answered["at"] - sent < 10, "not answered within 10 s"
    assert "interrupted: --resume continues it" in stdout
    state = read_checkpoint_state(boundary.parent)
    assert state.step == 20 and state.epochs_done == 1 and state.epoch_loss_count == 0
    cmd = _train_cmd(run, "--resume", "--bn-batches", "2")
    cmd[cmd.index("--steps") + 1] = "40"
    done = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "resuming from ckpt-000000020 (step 20)" in done.stdout
    assert "step 40/40; best val_badpix_0.07" in done.stdout


@pytest.mark.slow
def test_a_run_resumes_on_another_backend(tmp_path):
    """A run trained under TensorFlow resumes under PyTorch from its checkpoint
    (a .keras file is backend-neutral), says so, and records the new backend."""
    import importlib.util

    from epi_orm_keras.run_folder import read_log

    if importlib.util.find_spec("torch") is None:
        pytest.skip("torch is not installed (pip install torch --index-url "
                    "https://download.pytorch.org/whl/cpu)")
    run = tmp_path / "run"
    command = [sys.executable, "-c", "from epi_orm_keras.commands.train import main; "
               "raise SystemExit(main())", "--run-dir", str(run)]
    first = ["--backend", "tensorflow", *SHALLOW, "--steps", "4", "--steps-per-epoch",
             "2", "--synthetic", "1", "--synthetic-size", "64", "64", "--refocus", "2",
             "--texture-scenes", "--data-dir", str(tmp_path), "--val-pixels", "200",
             "--bn-batches", "2", "--batch-size", "16"]
    done = subprocess.run(command + first, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    done = subprocess.run(command + ["--backend", "torch", "--resume", "--steps", "6"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "resuming from ckpt-000000004 (step 4)" in done.stdout, done.stdout
    assert "the run was trained on tensorflow; it continues on torch" in done.stdout
    assert json.loads((run / "config.json").read_text())["backend"] == "torch"
    assert [int(float(row["step"])) for row in read_log(run / "log.csv")] == [2, 4, 6]


@pytest.mark.slow
def test_a_source_without_labels_trains_only_through_the_input_loss_seam(tmp_path, tiny_data,
                                                                           tiny_model):
    """An --extra-scenes folder without a GT (kind "none") beside a synthetic
    scene: refused by the paper's recipe, trained with TrainingHooks.input_loss,
    which sees every batch's inputs and predictions (the seam a study uses)."""
    import keras

    from epi_orm_keras import lightfield, synthetic
    from epi_orm_keras.run_folder import read_log
    from epi_orm_keras.training import TrainConfig, TrainConfigError, TrainingHooks, train

    import imageio.v3 as iio

    scene = tmp_path / "unlabelled"
    scene.mkdir()
    lf = synthetic.generate_light_field(7, synthetic.SyntheticConfig(height=48, width=48,
                                                                     min_size=8, max_size=20))
    for (row, col), view in lf.views.items():
        iio.imwrite(scene / lightfield.view_file_name(row, col), view)
    (scene / "parameters.cfg").write_text("[meta]\ndisp_min = -1.5\ndisp_max = 1.5\n")
    data = tiny_data(extra_scenes=(str(scene),))
    cfg = TrainConfig(run_dir=str(tmp_path / "run"), total_steps=3, steps_per_epoch=3,
                      batch_size=8, val_pixels=30, bn_batches=1, model=tiny_model(),
                      data=data)
    with pytest.raises(TrainConfigError, match=r"\['unlabelled'\] have no GT"):
        train(cfg, log=lambda *a: None, verbose=0)
    seen = []

    def mae_where_labelled(x, y, y_pred):
        seen.append(tuple(y_pred.shape))
        labelled = keras.ops.logical_not(keras.ops.isnan(y))
        error = keras.ops.where(labelled, keras.ops.abs(y_pred - keras.ops.nan_to_num(y)), 0.0)
        return keras.ops.mean(keras.ops.reshape(error, (keras.ops.shape(error)[0], -1)), axis=1)

    result = train(TrainConfig(**{**cfg.__dict__, "run_dir": str(tmp_path / "run2")}),
                   log=lambda *a: None, verbose=0,
                   hooks=TrainingHooks(name="seam", input_loss=mae_where_labelled))
    assert result["step"] == 3 and seen and seen[0][0] == 8
    assert np.isfinite(float(read_log(tmp_path / "run2" / "log.csv")[0]["loss"]))
    assert cache.load_cache(tmp_path / "run2" / "cache.h5", "top-first").kinds()[
        "unlabelled"] == "none"


def test_progress_counts_this_process_and_the_epoch_ends(monkeypatch):
    """After a resume the time left is this process's step rate (2 steps/s
    here) plus the last epoch end's time per epoch left; redirected, a line
    a minute; on a terminal the rate line starts a line of its own."""
    from epi_orm_keras import callbacks
    from epi_orm_keras.run_folder import RunState

    clock = [0.0]
    monkeypatch.setattr(callbacks.time, "perf_counter", lambda: clock[0])
    for bar in (False, True):
        lines, state = [], RunState(step=1000)
        line = callbacks.EpochLine(10, 2000, 200, "val_badpix_0.07", state, lines.append, bar=bar)
        line.on_epoch_begin(5)
        for _ in range(60):                   # 60 steps at 0.5 s each
            state.step += 1
            clock[0] += 0.5
            line.on_train_batch_end(0, {"loss": 0.5})
        rate = [t for t in lines if "steps/s" in t]
        assert len(rate) == 1 and "2.00 steps/s measured over 20 steps of this process" in rate[0]
        assert rate[0].startswith("\n") == bar
        # 979 steps at 2/s: 8m10s (no epoch end measured yet)
        assert "979 steps left: about 8m10s" in rate[0]
        assert (lines[0] == "epoch 6/10") == bar
        for _ in range(140):
            state.step += 1
            clock[0] += 0.5
            line.on_train_batch_end(0, {"loss": 0.5})
        minute = [t for t in lines if t.startswith("step ")]   # 60 s after the rate line
        assert minute == ([] if bar else ["step 1141/2000  left ~7m10s"])
        clock[0] += 30.0                      # validation and the checkpoint
        line.on_epoch_end(5, {"loss": 0.4, "val_badpix_0.07": 12.5})
        line.on_epoch_begin(6)
        # 800 steps at 2/s plus 4 epoch ends of 30 s
        assert lines[-1 - bar].endswith("left ~6m40s") and "epoch 6/10  step 1200/2000" in lines[-1 - bar]
        state.step += 1
        clock[0] += 0.5
        line.on_train_batch_end(0, {"loss": 0.5})
        assert line._left(1201) == pytest.approx(799 / 2 + 4 * 30)
