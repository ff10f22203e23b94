"""Shared fixtures. Tests that need the real HCI data read it from
``$EPI_ORM_DATA`` (set by .ci/run to ../shared/hci_dataset) and skip with that
reason when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("KERAS_BACKEND", "tensorflow")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from epi_orm_keras import data_folder  # noqa: E402
from epi_orm_keras.config import ModelConfig  # noqa: E402

# A relative data path is resolved once, from where pytest was started: tests
# that change the working directory or start subprocesses elsewhere see the same folder.
if os.environ.get(data_folder.DATA_ENV):
    os.environ[data_folder.DATA_ENV] = os.path.abspath(os.environ[data_folder.DATA_ENV])


def _data_root() -> Path | None:
    env = os.environ.get(data_folder.DATA_ENV)
    if env:
        return Path(env) if Path(env).is_dir() else None
    candidate = Path(__file__).resolve().parents[1] / "shared" / "hci_dataset"
    return candidate if candidate.is_dir() else None


def pytest_collection_modifyitems(config, items):
    """The slow tests first (in their order): under two xdist workers each
    takes its share of the long ones at the start, and the quick ones fill in
    at the end, instead of a long test starting last and running alone."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    root = _data_root()
    if root is None:
        pytest.skip(f"needs the HCI dataset: set {data_folder.DATA_ENV} to the hci_dataset folder "
                    "(../shared/hci_dataset)")
    return root


@pytest.fixture(scope="session")
def lytro_dir(data_dir) -> Path:
    path = data_dir.parent / "lytro" / "2067"
    if not path.is_dir():
        pytest.skip(f"needs the Lytro sample at {path}")
    return path


@pytest.fixture(scope="session")
def cotton(data_dir):
    return data_folder.load_scene("cotton", data_dir)


@pytest.fixture(scope="session")
def synthetic_small():
    """A seeded 96x128 synthetic light field (fast)."""
    from epi_orm_keras import synthetic

    cfg = synthetic.SyntheticConfig(height=96, width=128, n_planes=4, min_size=20, max_size=70)
    return synthetic.generate_light_field(7, cfg)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


TINY_MODEL = dict(filters=4, mid_blocks=1, res_blocks=1,
                  patch_width=ModelConfig.patch_width_for(4, 1, 1))
"""A network that builds and traces in half the paper's time: 4 filters, each
kind of block once past the four 2x2 blocks the 9 views need, 15-pixel patches."""

TINY_DATA = dict(data_dir=None, refocus=0, synthetic=1, synthetic_size=(64, 64), texture_scenes=(),
                 patch_width=TINY_MODEL["patch_width"])
"""Training data that builds a cache in seconds: one 64x64 synthetic light field."""


def _tiny_data(**overrides):
    from epi_orm_keras.config import CacheSettings

    return CacheSettings(**{**TINY_DATA, **overrides})


def _tiny_train_config(run_dir, steps, **overrides):
    from epi_orm_keras.config import TrainConfig

    base = dict(run_dir=str(run_dir), total_steps=steps, steps_per_epoch=5, batch_size=8, lr=1e-3,
                val_pixels=50, checkpoint_every=5, bn_batches=2, model=ModelConfig(**TINY_MODEL),
                data=_tiny_data())
    base.update(overrides)
    return TrainConfig(**base)


@pytest.fixture(scope="session")
def tiny_data():
    """``tiny_data(**overrides)``: :data:`TINY_DATA` as CacheSettings, with overrides."""
    return _tiny_data


@pytest.fixture(scope="session")
def tiny_model():
    """``tiny_model(**overrides)``: :data:`TINY_MODEL` as a ModelConfig, with overrides."""
    return lambda **overrides: ModelConfig(**{**TINY_MODEL, **overrides})


@pytest.fixture(scope="session")
def tiny_config():
    """``tiny_config(run_dir, steps, **overrides)``: a TrainConfig that trains in
    seconds (:data:`TINY_MODEL`, one 64x64 synthetic light field, epochs of 5 steps, a
    checkpoint every 5 steps); the one home of the tests' tiny settings."""
    return _tiny_train_config


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """A finished 10-step run of :func:`tiny_config` (epochs 1-2,
    checkpoints at steps 5 and 10) and train()'s result; copy it before use."""
    from epi_orm_keras.training import train

    run = tmp_path_factory.mktemp("tiny") / "run"
    result = train(_tiny_train_config(run, 10), log=lambda *a: None, verbose=0)
    assert sorted(p.name for p in run.glob("ckpt-*")) == ["ckpt-000000005", "ckpt-000000010"]
    return run, result


@pytest.fixture(scope="session")
def settings(tiny_data):
    """The tiny training data refocused at 2 levels (EPIR), with overrides."""
    return lambda **kw: tiny_data(**{"refocus": 2, **kw})


@pytest.fixture(scope="session")
def small_cache(tmp_path_factory, settings):
    path = tmp_path_factory.mktemp("cache") / "c.h5"
    from epi_orm_keras import cache

    cache.build_cache(path, settings(), log=lambda *a: None)
    return path


def _tiny_weights(folder, seed, name="tiny", gain=20):
    """A tiny EPI-ORM (4 filters, the paper's depth) with random weights, saved as a .keras file;
    ``gain`` scales the output layer's kernel (the spread of its outputs)."""
    import keras

    from epi_orm_keras.model import build_model

    keras.utils.set_random_seed(seed)
    model = build_model(ModelConfig(filters=4))
    head = model.get_layer("loss_output")
    head.set_weights([head.get_weights()[0] * gain, head.get_weights()[1]])
    path = folder / f"{name}.keras"
    model.save(path)
    return path


@pytest.fixture(scope="session")
def small_weights(tmp_path_factory):
    return _tiny_weights(tmp_path_factory.mktemp("weights"), 3)


@pytest.fixture(scope="session")
def spread_weights(tmp_path_factory):
    """Outputs 250x as spread as small_weights', so that the symmetric copies
    of a patch get predictions far apart compared with float rounding."""
    return _tiny_weights(tmp_path_factory.mktemp("spread"), 3, name="spread", gain=5000)


@pytest.fixture(scope="session")
def make_tiny_weights():
    """The function behind small_weights: ``(folder, seed, name, gain) -> .keras path``."""
    return _tiny_weights
