"""Execution settings shared by the CLIs: backend and precision.

``KERAS_BACKEND`` must be set before Keras is first imported, so the CLIs
call :func:`select_backend` right after parsing their arguments. It also
imports Keras there, quietly (:func:`quiet_import`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import os
import re
import sys
import tempfile
from pathlib import Path
from .errors import EpiOrmError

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

class RuntimeSettingError(EpiOrmError, ValueError):
    """A backend or precision that cannot be used in this process; the CLIs print it."""


BACKENDS = ("tensorflow", "jax", "torch")

BACKEND_MODULES = {"tensorflow": "tensorflow", "jax": "jax", "torch": "torch"}
"""The package each backend imports."""

BACKEND_INSTALL = {
    "tensorflow": "pip install tensorflow",
    "jax": "pip install jax",
    "torch": "pip install torch --index-url https://download.pytorch.org/whl/cpu (its CPU build)",
}
"""How a missing backend is installed."""
AUTO = "auto"
"""train.py's default ``--backend``: :func:`auto_training_backend` chooses."""

AUTO_COMPILE_STEPS = 5_000
"""Fewest steps left in a run for which ``--backend auto`` pays torch.compile's
minutes of compilation (one epoch of the paper's recipe): above the steps its
faster bf16 step takes to win a first compile back on the CPUs measured
(benchmarks/RESULTS.md, "Training per backend")."""

JIT_COMPILE_CHOICES = ("auto", "on", "off")
"""``--jit-compile``'s values (:func:`jit_compile_setting`)."""

BF16_TRAINING_EXACT = {"tensorflow": True, "torch": True, "jax": False}
"""Per backend, whether bf16 training (under torch: with torch.compile) learns
as TensorFlow fp32 does, by the rule of ``benchmarks/equal_learning.py``
(benchmarks/RESULTS.md, "Equal learning"): tensorflow's and torch's three
seeds passed; jax is not measured."""
PRECISIONS = ("fp32", "bf16", "auto")
"""Compute precisions: fp32 (the original's), bf16 (``mixed_bfloat16``), or
auto (:func:`resolve_precision`: bf16 where the machine has bf16 matrix units)."""


def _cpu_flags() -> set:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as handle:
            for line in handle:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def _cpu_bf16_units() -> list:
    """The CPU's bf16 matrix-unit flags (``amx_bf16``, ``avx512_bf16``) it has, sorted."""
    return sorted(_cpu_flags() & {"amx_bf16", "avx512_bf16"})


def _gpu_bf16() -> str | None:
    """The name of a GPU of the running backend with native bf16 (compute
    capability 8.0 or later), or None."""
    import keras

    backend = keras.backend.backend()
    try:
        if backend == "tensorflow":
            import tensorflow as tf

            for gpu in tf.config.list_physical_devices("GPU"):
                details = tf.config.experimental.get_device_details(gpu)
                if tuple(details.get("compute_capability", (0, 0))) >= (8, 0):
                    return details.get("device_name", gpu.name)
        elif backend == "jax":
            import jax

            for device in jax.devices():
                if device.platform == "gpu" and float(getattr(device, "compute_capability",
                                                              "0")) >= 8.0:
                    return device.device_kind
        elif backend == "torch":
            import torch

            if torch.cuda.is_available() and torch.cuda.get_device_capability() >= (8, 0):
                return torch.cuda.get_device_name()
    except Exception:  # a probe that fails means no usable GPU, never a failed run
        return None
    return None


def resolve_precision(precision: str) -> tuple[str, str]:
    """(``"fp32"`` or ``"bf16"``, the reason in words) for ``precision``.

    ``auto`` is bf16 where matrix units compute it natively (a GPU of compute
    capability >= 8.0, AMX-BF16 or AVX512-BF16), fp32 elsewhere, where bf16
    is emulated an order of magnitude slower (benchmarks/RESULTS.md).

    Raises:
        RuntimeSettingError: an unknown precision.
    """
    if precision not in PRECISIONS:
        raise RuntimeSettingError(f"unknown precision {precision!r}; choose from "
                                  f"{', '.join(PRECISIONS)}")
    if precision != "auto":
        return precision, "as asked"
    gpu = _gpu_bf16()
    if gpu:
        return "bf16", f"auto: the GPU {gpu} computes bf16 natively"
    native = _cpu_bf16_units()
    if native:
        return "bf16", f"auto: the CPU has bf16 matrix units ({', '.join(native)})"
    return "fp32", ("auto: no bf16 matrix units (no GPU of compute capability 8+, no AMX-BF16 "
                    "or AVX512-BF16 on the CPU), where bf16 is emulated and slower")


def _cuda_visible() -> bool:
    """Whether an NVIDIA driver shows a GPU, asked without importing a framework."""
    try:
        return any(Path("/proc/driver/nvidia/gpus").iterdir())
    except OSError:
        return False


def auto_training_backend(precision: str, steps_left: int) -> tuple[str, str]:
    """(backend, reason in words) that ``train.py --backend auto`` trains on.

    PyTorch with torch.compile where it is the fastest path that learns as
    TensorFlow fp32 does: bf16 (or auto) precision, a CPU with bf16 units
    (AMX-BF16 or AVX512-BF16) and no GPU (where it was measured), torch
    installed, :data:`BF16_TRAINING_EXACT`, and at least
    :data:`AUTO_COMPILE_STEPS` steps left to win its compile time back. TensorFlow otherwise; a set ``KERAS_BACKEND``, or Keras already
    imported, is kept. The reason names the first condition that decided.
    """
    if "keras" in sys.modules:
        import keras

        return keras.backend.backend(), "Keras is already imported with it"
    if os.environ.get("KERAS_BACKEND"):
        return os.environ["KERAS_BACKEND"], "KERAS_BACKEND is set"
    if precision == "fp32":
        return "tensorflow", "fp32, where TensorFlow's step is the fastest measured"
    if not BF16_TRAINING_EXACT["torch"]:
        return "tensorflow", ("torch.compile bf16 is not shown to learn as TensorFlow fp32 does "
                              "(benchmarks/RESULTS.md, Equal learning)")
    if _cuda_visible():
        return "tensorflow", "a GPU, where torch.compile's training has not been measured"
    units = _cpu_bf16_units()
    if not units:
        return "tensorflow", ("no bf16 units on the CPU (AMX-BF16 or AVX512-BF16), where bf16 "
                              "is emulated and slower")
    if importlib.util.find_spec("torch") is None:
        return "tensorflow", ("torch is not installed (its CPU build: pip install torch "
                              "--index-url https://download.pytorch.org/whl/cpu)")
    if steps_left < AUTO_COMPILE_STEPS:
        return "tensorflow", (f"{steps_left:,} steps left, fewer than the {AUTO_COMPILE_STEPS:,} "
                              "that win torch.compile's compile time back")
    return "torch", (f"torch.compile bf16 on a CPU with {', '.join(units)}: the fastest "
                     "training path measured, learning as TensorFlow fp32 does")


def jit_compile_setting(choice: str, backend: str, steps_left: int) -> bool | str:
    """``model.compile``'s ``jit_compile`` for ``--jit-compile choice``.

    ``auto`` is torch.compile under torch when at least :data:`AUTO_COMPILE_STEPS`
    steps are left (its compile minutes are then won back; a short run or a
    test stays eager), Keras' own ``"auto"`` elsewhere.
    """
    if choice != "auto":
        return choice == "on"
    return True if backend == "torch" and steps_left >= AUTO_COMPILE_STEPS else "auto"


def resolve_training_precision(precision: str, backend: str) -> tuple[str, str]:
    """:func:`resolve_precision` for training on ``backend``: ``auto`` takes
    bf16 only where it is native and :data:`BF16_TRAINING_EXACT` for the
    backend, so the default trains as the original's fp32 does."""
    chosen, reason = resolve_precision(precision)
    if precision == "auto" and chosen == "bf16" and not BF16_TRAINING_EXACT.get(backend):
        return "fp32", (f"auto: bf16 training on {backend} is not shown to learn as fp32 does "
                        "(benchmarks/RESULTS.md, Equal learning)")
    return chosen, reason


def with_training_precision(cfg, log=print):
    """A :class:`config.TrainConfig` with precision ``auto`` resolved for its
    backend (:func:`resolve_training_precision`) and the choice said."""
    if cfg.precision != "auto":
        return cfg
    chosen, reason = resolve_training_precision("auto", cfg.backend)
    log(f"--precision auto: {chosen} ({reason})")
    return dataclasses.replace(cfg, precision=chosen, precision_reason=reason)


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


def dtype_policy_name(precision: str) -> str:
    """A model's ``dtype`` policy: "float32" for fp32, "mixed_bfloat16" for bf16.

    Raises:
        RuntimeSettingError: an unknown precision, or an unresolved "auto".
    """
    if precision not in ("fp32", "bf16"):
        raise RuntimeSettingError(f"precision {precision!r} has no dtype policy; give fp32 or "
                                  "bf16 (auto is resolved first, runtime.resolve_precision)")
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


def distribution_scope(distribute: bool):
    """With ``distribute``, MirroredStrategy (TensorFlow) or DataParallel
    (JAX) over all local devices; else nothing.

    Raises:
        RuntimeSettingError: ``distribute`` under another backend.
    """
    import keras

    if not distribute:
        return contextlib.nullcontext()
    backend = keras.backend.backend()
    if backend == "tensorflow":
        import tensorflow as tf

        gpus = tf.config.list_logical_devices("GPU")
        devices = [d.name for d in (gpus or tf.config.list_logical_devices("CPU"))]
        print(f"distribute: MirroredStrategy over {len(devices)} devices")
        return tf.distribute.MirroredStrategy(devices=devices).scope()
    if backend == "jax":
        distribution = keras.distribution.DataParallel()
        keras.distribution.set_distribution(distribution)
        print(f"distribute: DataParallel over {len(distribution.device_mesh.devices.reshape(-1))} "
              "devices")
        return contextlib.nullcontext()
    raise RuntimeSettingError(f"TrainConfig.distribute supports the tensorflow and jax backends, "
                           f"not {backend}")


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


def plain_warnings() -> None:
    """Show Python warnings as one ``warning: ...`` line (the CLIs' form),
    without the source line Python prints by default."""
    import warnings

    warnings.formatwarning = lambda message, *args, **kwargs: f"warning: {message}\n"
