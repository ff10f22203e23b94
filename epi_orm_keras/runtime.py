"""Execution settings shared by the CLIs: backend and precision.

``KERAS_BACKEND`` must be set before Keras is first imported, so the CLIs
call :func:`select_backend` right after parsing their arguments. It also
imports Keras there, quietly (:func:`quiet_import`).
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile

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

class RuntimeSettingError(ValueError):
    """A backend or precision that cannot be used in this process; the CLIs print it."""


BACKENDS = ("tensorflow", "jax", "torch")
PRECISIONS = ("fp32", "bf16")


def select_backend(name: str | None) -> str:
    """Set ``KERAS_BACKEND`` (None keeps the environment's, default tensorflow).

    Raises:
        RuntimeSettingError: an unknown backend, or Keras already imported
            with another one.
    """
    name = name or os.environ.get("KERAS_BACKEND", "tensorflow")
    if name not in BACKENDS:
        raise RuntimeSettingError(f"unknown backend {name!r}; choose from {', '.join(BACKENDS)}")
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
    """Import Keras (and, for TensorFlow, probe its devices) with the C++
    start-up noise filtered out; anything else TensorFlow prints is shown."""
    with _filtered_stderr():
        import keras  # noqa: F401

        if backend == "tensorflow":
            import tensorflow as tf

            tf.config.list_physical_devices()


def dtype_policy_name(precision: str) -> str:
    """The Keras dtype policy of a precision: ``fp32`` -> "float32", ``bf16`` ->
    "mixed_bfloat16" (bf16 compute, fp32 weights; the model's output layer
    stays float32). Models take it as their ``dtype``
    (:class:`~epi_orm_keras.model.EPIORM`); no global policy is changed.

    Raises:
        RuntimeSettingError: an unknown precision.
    """
    if precision not in PRECISIONS:
        raise RuntimeSettingError(f"unknown precision {precision!r}; choose from "
                                  f"{', '.join(PRECISIONS)}")
    return "mixed_bfloat16" if precision == "bf16" else "float32"


@contextlib.contextmanager
def dtype_policy_scope(name: str | None):
    """Keras' global dtype policy set to ``name`` inside the block and restored
    after it (None: unchanged): how a model is built, or a file written
    without its own policy is loaded, in a given precision."""
    import keras

    previous = keras.config.dtype_policy()
    if name is not None:
        keras.config.set_dtype_policy(name)
    try:
        yield
    finally:
        keras.config.set_dtype_policy(previous)
