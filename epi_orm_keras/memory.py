"""Memory estimates of a model batch, checked before the work starts."""

from __future__ import annotations

import os

from .errors import RuntimeSettingError

INFERENCE_BYTES_PER_PIXEL = 2.5e6
"""Peak memory per pixel of a prediction batch for the paper's 128 filters
(activations of a patch pair), from evaluate.py's peak RSS at batch 512."""

TRAINING_BYTES_PER_SAMPLE = 10e6
"""The same for a training sample (activations kept for the backward pass)."""


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (``MemAvailable``), or None."""
    try:
        with open("/proc/meminfo", encoding="ascii") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(need: float, what: str, advice: str) -> None:
    """Raise RuntimeSettingError, naming ``what`` and ``advice``, when ``need``
    bytes exceed the available memory."""
    free = available_memory()
    if free is not None and need > free:
        raise RuntimeSettingError(f"{what} needs about {need / 2**30:,.1f} GiB of memory and "
                                  f"{free / 2**30:,.1f} GiB is available: {advice}")


def check_batch_memory(batch: int, filters: int, training: bool, flag: str) -> None:
    """:func:`check_memory` of a model batch (:data:`INFERENCE_BYTES_PER_PIXEL`,
    :data:`TRAINING_BYTES_PER_SAMPLE`, in proportion to ``filters``)."""
    per = TRAINING_BYTES_PER_SAMPLE if training else INFERENCE_BYTES_PER_PIXEL
    check_memory(batch * per * filters / 128, f"{flag} {batch} with {filters} filters",
                 f"lower {flag}")
