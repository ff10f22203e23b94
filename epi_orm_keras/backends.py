"""Starting Keras on a backend: ``KERAS_BACKEND`` must be set before Keras
is first imported, so the CLIs call :func:`select_backend` right after
parsing their flags; it imports Keras there with TensorFlow's C++ start-up
lines filtered out (:func:`quiet_import`)."""

from __future__ import annotations

import contextlib
import importlib.util
import os
import re
import sys
import tempfile

from .errors import RuntimeSettingError
from .plan import BACKENDS

NOISE = re.compile(
    r"WARNING: All log messages before absl::InitializeLog\(\) is called"
    r"|oneDNN custom operations are on"
    r"|failed call to cuInit"
    r"|Unable to register cu(DNN|FFT|BLAS) factory"
    r"|computation placer already registered"
    r"|TF-TRT Warning"
    r"|This TensorFlow binary is optimized to use available CPU instructions"
    r"|To enable the following instructions"
    r"|=== Source Location Trace: ==="
    r"|^\S+/cuda_status\.cc:\d+"
    r"|^\s*$")
"""Start-up lines TensorFlow's C++ runtime prints on every CPU-only start
(the CUDA probe, the oneDNN notice): not errors, and they bury real ones."""

BACKEND_MODULES = {"tensorflow": "tensorflow", "jax": "jax", "torch": "torch"}
"""The package each backend imports."""

BACKEND_INSTALL = {
    "tensorflow": "pip install tensorflow",
    "jax": "pip install jax",
    "torch": "pip install torch --index-url https://download.pytorch.org/whl/cpu (its CPU build)",
}
"""How a missing backend is installed."""


def select_inference_backend(name: str | None) -> tuple[str, str]:
    """:func:`select_backend` for prediction, with the reason in words:
    ``name`` as asked, else ``KERAS_BACKEND``, else TensorFlow, the fastest
    inference path measured (benchmarks/RESULTS.md, "Training per backend")."""
    reason = ("as asked" if name else "KERAS_BACKEND is set" if os.environ.get("KERAS_BACKEND")
              else "the default: the fastest inference path measured")
    return select_backend(name), reason


def select_backend(name: str | None) -> str:
    """Set ``KERAS_BACKEND`` (None keeps the environment's, default tensorflow).

    Raises:
        RuntimeSettingError: an unknown backend, or Keras already imported
            with another one.
    """
    name = name or os.environ.get("KERAS_BACKEND", "tensorflow")
    if name not in BACKENDS:
        raise RuntimeSettingError(f"unknown backend {name!r}; choose from {', '.join(BACKENDS)}")
    if importlib.util.find_spec(BACKEND_MODULES[name]) is None:
        raise RuntimeSettingError(f"backend {name!r} is not installed: {BACKEND_INSTALL[name]}")
    if "keras" in sys.modules:
        import keras

        if keras.backend.backend() != name:
            raise RuntimeSettingError(f"Keras is already running with backend "
                                      f"{keras.backend.backend()!r}; "
                             f"cannot switch to {name!r} in this process")
    os.environ["KERAS_BACKEND"] = name
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    if "keras" not in sys.modules:
        quiet_import(name)
    return name


@contextlib.contextmanager
def _filtered_stderr():
    """Collect what C++ code writes to file descriptor 2 meanwhile, then write
    back every line that is not :data:`NOISE`."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            kept = [line for line in sink.read().decode("utf-8", "replace").splitlines()
                    if not NOISE.search(line)]
            if kept:
                print("\n".join(kept), file=sys.stderr)


def quiet_import(backend: str) -> None:
    """Import Keras and TensorFlow (and, for TensorFlow, probe its devices)
    with the C++ start-up noise filtered out; anything else TensorFlow prints
    is shown. TensorFlow is imported under every backend because Keras'
    ``model.save`` imports it anyway (its file utilities), later and unfiltered."""
    with _filtered_stderr():
        import keras  # noqa: F401
        import tensorflow as tf

        if backend == "tensorflow":
            tf.config.list_physical_devices()
