"""Execution settings shared by the CLIs: backend and precision.

``KERAS_BACKEND`` must be set before Keras is first imported, so the CLIs
call :func:`select_backend` right after parsing their arguments.
"""

from __future__ import annotations

import os
import sys

BACKENDS = ("tensorflow", "jax", "torch")
PRECISIONS = ("fp32", "bf16")


def select_backend(name: str | None) -> str:
    """Set ``KERAS_BACKEND`` (None keeps the environment's, default tensorflow).

    Raises:
        SystemExit: Keras was already imported with another backend.
    """
    name = name or os.environ.get("KERAS_BACKEND", "tensorflow")
    if name not in BACKENDS:
        raise SystemExit(f"unknown backend {name!r}; choose from {', '.join(BACKENDS)}")
    if "keras" in sys.modules:
        import keras

        if keras.backend.backend() != name:
            raise SystemExit(f"Keras is already running with backend {keras.backend.backend()!r}; "
                             f"cannot switch to {name!r} in this process")
    os.environ["KERAS_BACKEND"] = name
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    return name


def set_precision(precision: str) -> None:
    """``fp32`` or ``bf16`` (Keras ``mixed_bfloat16``: bf16 compute, fp32 weights;
    the model's output layer stays float32)."""
    import keras

    if precision not in PRECISIONS:
        raise SystemExit(f"unknown precision {precision!r}; choose from {', '.join(PRECISIONS)}")
    keras.mixed_precision.set_dtype_policy("mixed_bfloat16" if precision == "bf16" else "float32")
