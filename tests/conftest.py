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

from epi_orm_keras import lightfield  # noqa: E402


def _data_root() -> Path | None:
    env = os.environ.get(lightfield.DATA_ENV)
    if env:
        return Path(env) if Path(env).is_dir() else None
    candidate = Path(__file__).resolve().parents[2] / "shared" / "hci_dataset"
    return candidate if candidate.is_dir() else None


@pytest.fixture(scope="session")
def data_dir() -> Path:
    root = _data_root()
    if root is None:
        pytest.skip(f"needs the HCI dataset: set {lightfield.DATA_ENV} to the hci_dataset folder "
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
    return lightfield.load_scene("cotton", data_dir)


@pytest.fixture(scope="session")
def synthetic_small():
    """A seeded 96x128 synthetic light field (fast)."""
    from epi_orm_keras import synthetic

    cfg = synthetic.SyntheticConfig(height=96, width=128, n_planes=4, min_size=20, max_size=70)
    return synthetic.generate_light_field(7, cfg)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
