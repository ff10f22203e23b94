"""The benchmarks measure what they say: the speed benchmark's two
inference precisions are two different networks, built as evaluate.py builds them."""

import importlib.util
from pathlib import Path

import pytest

_SPEC = importlib.util.spec_from_file_location(
    "speed", Path(__file__).resolve().parents[1] / "benchmarks" / "speed.py")
speed = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(speed)


def test_speed_builds_bf16_inference_in_bf16():
    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.model import build_model

    trained = build_model(ModelConfig(filters=4))
    for fold in (False, True):
        models = speed.inference_models(trained, fold)
        assert models["fp32"].policy == "float32"
        assert models["bf16"].policy == "mixed_bfloat16"
        conv = [layer for layer in models["bf16"].layers if layer.name == "S3_c21"][0]
        assert conv.compute_dtype == "bfloat16"
        assert [layer for layer in models["fp32"].layers
                if layer.name == "S3_c21"][0].compute_dtype == "float32"


def test_matmul_ceilings_name_each_way_and_size():
    found = speed.matmul_ceilings("bf16", sizes=(64,), repeats=1, warmup=1)
    assert set(found) == {("TensorFlow matmul", 64), ("compiled Dense", 64)}
    assert all(rate > 0 for rate in found.values())


@pytest.mark.slow
def test_speed_times_training_per_backend_in_its_own_process():
    """One ``training <backend> <precision> <mode>`` line per precision and mode,
    from a child process of that backend, with a positive rate and compile time."""
    import re

    lines = speed.backend_training("tensorflow", steps=2, batch=8, repeats=1, filters=4,
                                   modes=("default",))
    assert len(lines) == 2, lines
    for precision, line in zip(("fp32", "bf16"), lines):
        found = re.fullmatch(rf"training tensorflow {precision} default: ([0-9.]+) steps/s at "
                             r"batch 8 \(first step ([0-9.]+) s: compile ([0-9.]+) s\)", line)
        assert found and float(found[1]) > 0, line
    missing = speed.backend_training("nonexistent", 1, 8, 1, 4)
    assert len(missing) == 1 and missing[0].startswith("training nonexistent: not timed ("), missing


def test_the_naive_port_computes_the_same_network_the_original_way():
    """The naive port (the original's whole relation, then the centre row)
    predicts what the project's network predicts from the same weights,
    and a backend line gets its ratio to it."""
    import numpy as np

    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.model import build_model

    cfg = ModelConfig(filters=4)
    ours, naive = build_model(cfg), speed.naive_port(cfg)
    assert type(naive.get_layer("ORM_input_x")).__name__ == "FullRelation"
    assert type(ours.get_layer("ORM_input_x")).__name__ == "OrientedRelation"
    naive.set_weights(ours.get_weights())
    rng = np.random.default_rng(0)
    inputs = [rng.random((16, 9, 29, 3), np.float32) for _ in range(2)]
    np.testing.assert_allclose(naive.predict_on_batch(inputs), ours.predict_on_batch(inputs),
                               rtol=1e-5, atol=1e-6)
    line = "training torch bf16 compiled: 2.46 steps/s at batch 128 (first step 67.2 s)"
    assert speed.against_naive(line, {"bf16": 1.64}) == line + "; 1.50x the naive port"
    assert speed.against_naive("training jax: not timed (x)", {"bf16": 1.0}).endswith("(x)")
