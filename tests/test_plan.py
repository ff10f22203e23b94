"""The execution plan: the rule of train.py's ``auto`` backend, precision and
compile, decided before Keras is imported."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from epi_orm_keras import errors, plan


@pytest.fixture
def machine(monkeypatch):
    """A machine where every condition for torch.compile holds; a test
    breaks one at a time."""
    monkeypatch.delitem(sys.modules, "keras", raising=False)   # only looked up, never imported
    monkeypatch.delenv("KERAS_BACKEND", raising=False)
    monkeypatch.setitem(plan.BF16_TRAINING_EXACT, "torch", True)
    monkeypatch.setattr(plan, "_cuda_visible", lambda: False)
    monkeypatch.setattr(plan, "_cpu_flags", lambda: {"avx512f", "amx_bf16", "amx_tile"})
    monkeypatch.setattr(plan.importlib.util, "find_spec",
                        lambda name: object() if name == "torch" else None)
    return monkeypatch


def _backend(precision, steps):
    chosen = plan.training_plan(precision, "auto", "auto", steps)
    return chosen.backend, chosen.reasons["backend"]


def test_auto_backend_takes_torch_compile_only_where_every_condition_holds(machine):
    steps = plan.AUTO_COMPILE_STEPS
    assert _backend("bf16", steps)[0] == "torch"
    assert _backend("auto", steps)[0] == "torch"
    backend, reason = _backend("bf16", steps - 1)
    assert backend == "tensorflow" and f"{steps - 1:,} steps left" in reason
    assert _backend("fp32", 10**6) == ("tensorflow",
                                       "fp32, where TensorFlow's step is the fastest measured")
    machine.setattr(plan.importlib.util, "find_spec", lambda name: None)
    backend, reason = _backend("bf16", steps)
    assert backend == "tensorflow" and "torch is not installed" in reason
    machine.setattr(plan.importlib.util, "find_spec",
                    lambda name: object() if name == "torch" else None)
    machine.setattr(plan, "_cpu_flags", lambda: {"avx512f", "avx512_bf16"})
    assert _backend("bf16", steps) == ("torch", "torch.compile bf16 on a CPU with avx512_bf16: "
                                       "the fastest training path measured, learning as "
                                       "TensorFlow fp32 does")
    machine.setattr(plan, "_cpu_flags", lambda: {"avx512f", "avx2"})
    backend, reason = _backend("bf16", steps)
    assert backend == "tensorflow" and "no bf16 units on the CPU" in reason
    machine.setattr(plan, "_cuda_visible", lambda: True)
    assert "a GPU" in _backend("bf16", steps)[1]
    machine.setitem(plan.BF16_TRAINING_EXACT, "torch", False)
    assert "Equal learning" in _backend("bf16", steps)[1]
    machine.setenv("KERAS_BACKEND", "jax")
    assert _backend("bf16", steps) == ("jax", "KERAS_BACKEND is set")


def test_precision_auto_takes_bf16_only_where_it_learns_the_same(machine):
    machine.setattr(plan, "_gpu_bf16", lambda: None)
    machine.setitem(plan.BF16_TRAINING_EXACT, "tensorflow", False)
    chosen = plan.training_plan("auto", "torch", "auto", 10)
    assert (chosen.precision, chosen.reasons["precision"]) == (
        "bf16", "auto: the CPU has bf16 matrix units (amx_bf16)")
    chosen = plan.training_plan("auto", "tensorflow", "auto", 10)
    assert chosen.precision == "fp32"
    assert "bf16 training on tensorflow is not shown" in chosen.reasons["precision"]
    chosen = plan.training_plan("bf16", "tensorflow", "auto", 10)
    assert (chosen.precision, chosen.reasons["precision"]) == ("bf16", "as asked")
    machine.setattr(plan, "_cpu_flags", lambda: {"avx2"})
    assert plan.training_plan("auto", "torch", "auto", 10).precision == "fp32"


def test_jit_compile_auto_compiles_torch_only_for_a_long_run_and_xla_on_a_gpu(machine):
    steps = plan.AUTO_COMPILE_STEPS

    def jit(choice, backend, steps_left, distribute=False):
        return plan.training_plan("fp32", backend, choice, steps_left, distribute).jit_compile

    assert jit("auto", "torch", steps) is True and jit("auto", "torch", steps - 1) is False
    assert jit("auto", "tensorflow", 10**6) is False            # a CPU: no XLA (Keras' rule)
    assert jit("auto", "jax", 1) is True
    assert jit("on", "tensorflow", 1) is True and jit("off", "torch", 10**6) is False
    machine.setattr(plan, "_cuda_visible", lambda: True)
    assert jit("auto", "tensorflow", 1) is True and jit("auto", "tensorflow", 1, True) is False
    with pytest.raises(errors.RuntimeSettingError, match="unknown jit_compile"):
        plan.training_plan("fp32", "tensorflow", "yes", 1)


def test_the_plan_round_trips_through_config_json_and_old_runs_still_load(tmp_path):
    """config.json holds the plan as one record; a run started before the plan
    (precision resolved, precision_reason and backend_reason beside it) loads,
    and its precision is what a resume keeps."""
    import json

    from epi_orm_keras.config import TrainConfig
    from epi_orm_keras.run_folder import read_run_config

    chosen = plan.training_plan("fp32", "tensorflow", "off", 100)
    cfg = TrainConfig(run_dir=str(tmp_path), plan=chosen.to_dict())
    (tmp_path / "config.json").write_text(json.dumps(cfg.to_dict()))
    assert read_run_config(tmp_path).execution == chosen
    old = {k: v for k, v in cfg.to_dict().items() if k != "plan"}
    old.update(precision="fp32", precision_reason="auto: no bf16 matrix units",
               backend="tensorflow", backend_reason="fp32, where TensorFlow's step is the "
               "fastest measured", run_id="084b60bb8c95")
    (tmp_path / "config.json").write_text(json.dumps(old))
    loaded = read_run_config(tmp_path)
    assert loaded.precision == "fp32" and loaded.plan is None


def test_train_py_decides_the_plan_before_keras_is_imported(tmp_path):
    """A resume's steps left (its newest checkpoint's step) go into the rule;
    each choice and its reason are printed and kept in the config as one
    record; Keras is still not imported then."""
    run = tmp_path / "run"
    (run / "ckpt-000004000").mkdir(parents=True)
    code = ("import sys; from epi_orm_keras.commands import train; "
            "args = train.parse_args(sys.argv[1:]); "
            "cfg = train.choose_plan(train.resolve_config(args), args.resume); "
            "print(cfg.execution.backend, cfg.execution.reasons['backend'], "
            "'keras' in sys.modules, sep='|')")
    env = {k: v for k, v in os.environ.items() if k != "KERAS_BACKEND"}
    done = subprocess.run([sys.executable, "-c", code, "--run-dir", str(run), "--resume",
                           "--steps", "5000", "--precision", "bf16", "--data-dir", str(tmp_path)],
                          env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]
    *said, result = done.stdout.strip().splitlines()
    backend, reason, imported = result.split("|")
    assert said[0] == f"--backend: {backend} ({reason})" and said[1].startswith("--precision: ")
    assert backend == "tensorflow" and imported == "False"
    if (plan.BF16_TRAINING_EXACT["torch"] and plan._cpu_bf16_units()
            and not plan._cuda_visible() and plan.importlib.util.find_spec("torch")):
        assert "1,000 steps left" in reason
    done = subprocess.run([sys.executable, "-c", code, "--run-dir", str(run), "--backend",
                           "torch", "--data-dir", str(tmp_path)],
                          env=env, capture_output=True, text=True, timeout=60)
    assert done.stdout.strip().splitlines()[-1] == "torch|as asked|False"


def test_a_resume_compiles_as_its_own_plan_says(tmp_path):
    """The checkpoint keeps the compile of the process that wrote it (here
    XLA); a resume takes its own plan's (through Keras' public setter)."""
    import dataclasses

    from epi_orm_keras import training
    from epi_orm_keras.config import ModelConfig, TrainConfig
    from epi_orm_keras.model import build_model
    from epi_orm_keras.optimizer import compile_model
    from epi_orm_keras.run_folder import RunState, resume_point, save_checkpoint

    small = ModelConfig(filters=2)
    model = build_model(small)
    compile_model(model, 1e-4, jit_compile=True)
    save_checkpoint(tmp_path, model, RunState(step=10, run_id="r"))
    off = plan.training_plan("fp32", "tensorflow", "off", 10)
    cfg = TrainConfig(run_dir=str(tmp_path), total_steps=20, backend="tensorflow",
                      model=small, plan=off.to_dict())
    point = resume_point(tmp_path, print)
    assert point[2].jit_compile is True
    model, _ = training._resumed_model(cfg, point, training.TrainingHooks(), print)
    assert model.jit_compile is False
    on = plan.training_plan("fp32", "tensorflow", "on", 10)
    cfg = dataclasses.replace(cfg, plan=on.to_dict())
    model, _ = training._resumed_model(cfg, point, training.TrainingHooks(), print)
    assert model.jit_compile is True


@pytest.mark.slow
def test_a_run_written_before_the_plan_resumes(tiny_run, tmp_path):
    """config.json of the earlier layout (the resolved precision and backend,
    each with a reason field) resumes; the new config.json holds the plan."""
    import json
    import shutil

    from epi_orm_keras.run_folder import read_run_config
    from epi_orm_keras.training import train

    run = tmp_path / "run"
    shutil.copytree(tiny_run[0], run)
    saved = json.loads((run / "config.json").read_text())
    del saved["plan"]
    saved.update(precision="fp32", precision_reason="auto: no bf16 matrix units",
                 backend="tensorflow", backend_reason="fp32, where TensorFlow's step is the "
                 "fastest measured")
    saved["run_dir"] = str(run)
    (run / "config.json").write_text(json.dumps(saved))
    cfg = read_run_config(run)
    cfg.total_steps = 15
    result = train(cfg, resume=True, log=lambda *a: None, verbose=0)
    assert result["step"] == 15
    again = json.loads((run / "config.json").read_text())
    assert again["plan"]["precision"] == "fp32" and "precision_reason" not in again
