"""train.py's backend and compile choice: the rule of ``--backend auto`` and
``--jit-compile auto``, decided before Keras is imported."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from epi_orm_keras import runtime


@pytest.fixture
def machine(monkeypatch):
    """A machine where every condition for torch.compile holds; a test
    breaks one at a time."""
    monkeypatch.delitem(sys.modules, "keras", raising=False)   # only looked up, never imported
    monkeypatch.delenv("KERAS_BACKEND", raising=False)
    monkeypatch.setitem(runtime.BF16_TRAINING_EXACT, "torch", True)
    monkeypatch.setattr(runtime, "_cuda_visible", lambda: False)
    monkeypatch.setattr(runtime, "_cpu_flags", lambda: {"avx512f", "amx_bf16", "amx_tile"})
    monkeypatch.setattr(runtime.importlib.util, "find_spec",
                        lambda name: object() if name == "torch" else None)
    return monkeypatch


def test_auto_backend_takes_torch_compile_only_where_every_condition_holds(machine):
    choose = runtime.auto_training_backend
    steps = runtime.AUTO_COMPILE_STEPS
    assert choose("bf16", steps)[0] == "torch"
    assert choose("auto", steps)[0] == "torch"
    backend, reason = choose("bf16", steps - 1)
    assert backend == "tensorflow" and f"{steps - 1:,} steps left" in reason
    assert choose("fp32", 10**6) == ("tensorflow",
                                     "fp32, where TensorFlow's step is the fastest measured")
    machine.setattr(runtime.importlib.util, "find_spec", lambda name: None)
    backend, reason = choose("bf16", steps)
    assert backend == "tensorflow" and "torch is not installed" in reason
    machine.setattr(runtime.importlib.util, "find_spec",
                    lambda name: object() if name == "torch" else None)
    machine.setattr(runtime, "_cpu_flags", lambda: {"avx512f", "avx512_bf16"})
    assert choose("bf16", steps) == ("torch", "torch.compile bf16 on a CPU with avx512_bf16: "
                                     "the fastest training path measured, learning as "
                                     "TensorFlow fp32 does")
    machine.setattr(runtime, "_cpu_flags", lambda: {"avx512f", "avx2"})
    backend, reason = choose("bf16", steps)
    assert backend == "tensorflow" and "no bf16 units on the CPU" in reason
    machine.setattr(runtime, "_cuda_visible", lambda: True)
    assert "a GPU" in choose("bf16", steps)[1]
    machine.setitem(runtime.BF16_TRAINING_EXACT, "torch", False)
    assert "Equal learning" in choose("bf16", steps)[1]
    machine.setenv("KERAS_BACKEND", "jax")
    assert choose("bf16", steps) == ("jax", "KERAS_BACKEND is set")


def test_training_precision_auto_takes_bf16_only_where_it_learns_the_same(machine):
    machine.setattr(runtime, "_gpu_bf16", lambda: None)
    machine.setitem(runtime.BF16_TRAINING_EXACT, "tensorflow", False)
    assert runtime.resolve_training_precision("auto", "torch") == (
        "bf16", "auto: the CPU has bf16 matrix units (amx_bf16)")
    chosen, reason = runtime.resolve_training_precision("auto", "tensorflow")
    assert chosen == "fp32" and "bf16 training on tensorflow is not shown" in reason
    assert runtime.resolve_training_precision("bf16", "tensorflow") == ("bf16", "as asked")
    machine.setattr(runtime, "_cpu_flags", lambda: {"avx2"})
    assert runtime.resolve_training_precision("auto", "torch")[0] == "fp32"


def test_jit_compile_auto_compiles_torch_only_for_a_long_run():
    steps = runtime.AUTO_COMPILE_STEPS
    setting = runtime.jit_compile_setting
    assert setting("auto", "torch", steps) is True
    assert setting("auto", "torch", steps - 1) == "auto"
    assert setting("auto", "tensorflow", 10**6) == "auto"
    assert setting("on", "tensorflow", 1) is True
    assert setting("off", "torch", 10**6) is False


def test_train_py_decides_the_backend_before_keras_is_imported(tmp_path):
    """A resume's steps left (its newest checkpoint's step) go into the rule;
    the choice and its reason are printed and kept in the config; Keras is
    still not imported then."""
    run = tmp_path / "run"
    (run / "ckpt-000004000").mkdir(parents=True)
    code = ("import sys; from epi_orm_keras.commands import train; "
            "args = train.parse_args(sys.argv[1:]); "
            "cfg = train.choose_backend(train.resolve_config(args), args.resume); "
            "print(cfg.backend, cfg.backend_reason, 'keras' in sys.modules, sep='|')")
    env = {k: v for k, v in os.environ.items() if k != "KERAS_BACKEND"}
    done = subprocess.run([sys.executable, "-c", code, "--run-dir", str(run), "--resume",
                           "--steps", "5000", "--precision", "bf16", "--data-dir", str(tmp_path)],
                          env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]
    said, result = done.stdout.strip().splitlines()
    backend, reason, imported = result.split("|")
    assert said == f"--backend auto: {backend} ({reason})"
    assert backend == "tensorflow" and imported == "False"
    if (runtime.BF16_TRAINING_EXACT["torch"] and runtime._cpu_bf16_units()
            and not runtime._cuda_visible() and runtime.importlib.util.find_spec("torch")):
        assert "1,000 steps left" in reason
    done = subprocess.run([sys.executable, "-c", code, "--run-dir", str(run), "--backend",
                           "torch", "--data-dir", str(tmp_path)],
                          env=env, capture_output=True, text=True, timeout=60)
    assert done.stdout.strip() == "torch|as asked|False"



def test_a_resume_recompiles_as_its_own_process_decides(tmp_path):
    """The checkpoint keeps the compile of the process that wrote it (here
    XLA); a resume with --jit-compile auto under TensorFlow on a CPU goes
    back to Keras' choice (no XLA), and on asks for it again."""
    import dataclasses

    from epi_orm_keras import training
    from epi_orm_keras.config import ModelConfig, TrainConfig
    from epi_orm_keras.model import build_model
    from epi_orm_keras.optimizer import compile_model
    from epi_orm_keras.run_folder import resume_point, save_checkpoint

    small = ModelConfig(filters=2)
    model = build_model(small)
    compile_model(model, 1e-4, jit_compile=True)
    save_checkpoint(tmp_path, model, {"step": 10, "run_id": "r"})
    cfg = TrainConfig(run_dir=str(tmp_path), total_steps=20, backend="tensorflow",
                      model=small)
    point = resume_point(tmp_path, print)
    assert point[2].jit_compile is True
    model, _ = training._resumed_model(cfg, point, training.TrainingHooks(), print)
    assert model.jit_compile is False
    cfg = dataclasses.replace(cfg, jit_compile="on")
    model, _ = training._resumed_model(cfg, point, training.TrainingHooks(), print)
    assert model.jit_compile is True
