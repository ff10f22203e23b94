"""Model soups (soup.py): the average is the mean of every variable, and the
CLI refuses bad input before it averages anything."""

import keras
import numpy as np
import pytest

from epi_orm_keras.config import ModelConfig
from epi_orm_keras.model import build_model, weighted_layer_names
from epi_orm_keras.weights import WeightsError
from experiments.self_training.soup import average_models, main


@pytest.mark.slow
def test_average_models_is_the_mean_of_every_variable(tmp_path):
    """average_models: each variable (kernels, BN scale, offset and
    statistics) is the mean of the files'; a frozen-BN model averages with a
    plain one by layer name; other architectures are refused, naming the file."""
    cfg = ModelConfig(filters=4)
    paths, models = [], []
    for seed, bn in ((1, "layer"), (2, "frozen"), (3, "layer")):
        keras.utils.set_random_seed(seed)
        model = build_model(cfg, batch_norm=bn)
        bn_layer = model.get_layer("res1_BN1")
        rng = np.random.default_rng(seed)
        bn_layer.set_weights([rng.uniform(0.5, 2, w.shape).astype(np.float32)
                              for w in bn_layer.get_weights()])
        paths.append(tmp_path / f"m{seed}.keras")
        model.save(paths[-1])
        models.append(model)
    soup, soup_cfg = average_models(paths)
    assert soup_cfg == cfg
    for name in weighted_layer_names(soup):
        expected = [np.mean([m.get_layer(name).get_weights()[i] for m in models], axis=0)
                    for i in range(len(soup.get_layer(name).get_weights()))]
        for got, want in zip(soup.get_layer(name).get_weights(), expected):
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    assert all(layer.trainable for layer in soup.layers)   # plain BN layers
    other = tmp_path / "other.keras"
    build_model(ModelConfig(filters=8)).save(other)
    with pytest.raises(WeightsError, match=r"other\.keras.*filters"):
        average_models([paths[0], other])
    with pytest.raises(WeightsError, match="two or more"):
        average_models(paths[:1])


def test_soup_cli_refuses_bad_input_before_averaging(tmp_path, capsys):
    """One input, a missing file, --out a folder or under a file: the parser's
    one line; a truncated file or two architectures: one line, nothing written."""
    cfg = ModelConfig(filters=4)
    good = [tmp_path / "a.keras", tmp_path / "b.keras"]
    for path in good:
        build_model(cfg).save(path)
    with pytest.raises(SystemExit):
        main([str(good[0]), "--out", str(tmp_path / "s.keras")])
    assert "two or more" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*map(str, good), "--out", str(tmp_path)])
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main([*map(str, good), "--out", str(blocker / "s.keras")]) == 2
    assert str(blocker) in capsys.readouterr().err
    truncated = tmp_path / "t.keras"
    truncated.write_bytes(good[0].read_bytes()[:100])
    assert main([str(good[0]), str(truncated), "--out", str(tmp_path / "s.keras")]) == 2
    err = capsys.readouterr().err
    assert "t.keras" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s.keras").exists()
    assert main([*map(str, good), "--out", str(tmp_path / "s.keras")]) == 0
    assert (tmp_path / "s.keras.json").is_file()


def test_the_kept_student_loads():
    """The study's published student.keras (plain BN, fp32, top-first) loads
    through the core's reader, like the bundled weights."""
    from pathlib import Path

    from epi_orm_keras.weights import load_model_file

    model = load_model_file(Path(__file__).resolve().parent / "student.keras")
    assert model.model_config == ModelConfig()
    assert model.batch_norm == "layer" and model.policy == "float32"
