"""The execution plan: which backend, precision and compile a process runs
with, decided from the machine before Keras is imported (:func:`training_plan`
for training, :func:`resolve_precision` for prediction)."""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

from .errors import RuntimeSettingError

BACKENDS = ("tensorflow", "jax", "torch")

AUTO = "auto"
"""The default of ``--backend``, ``--precision`` and ``--jit-compile``: the plan decides."""

PRECISIONS = ("fp32", "bf16", AUTO)
"""Compute precisions: fp32 (the original's), bf16 (``mixed_bfloat16``), or auto."""

JIT_COMPILE_CHOICES = (AUTO, "on", "off")

AUTO_COMPILE_STEPS = 5_000
"""Fewest steps left in a run for which torch.compile's minutes of
compilation are won back by its faster bf16 step (one epoch of the paper's
recipe; benchmarks/RESULTS.md, "Training per backend")."""

BF16_TRAINING_EXACT = {"tensorflow": True, "torch": True, "jax": False}
"""Per backend, whether bf16 training (under torch: with torch.compile) learns
as TensorFlow fp32 does, by the rule of ``benchmarks/equal_learning.py``
(benchmarks/RESULTS.md, "Equal learning"): tensorflow's and torch's three
seeds passed; jax is not measured."""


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


def _cuda_visible() -> bool:
    """Whether an NVIDIA driver shows a GPU, asked without importing a framework."""
    try:
        return any(Path("/proc/driver/nvidia/gpus").iterdir())
    except OSError:
        return False


def _gpu_bf16() -> str | None:
    """The name of a GPU with native bf16 (compute capability 8.0 or later),
    asked of ``nvidia-smi`` (no framework imported), or None."""
    if not _cuda_visible():
        return None
    try:
        listed = subprocess.run(["nvidia-smi", "--query-gpu=name,compute_cap",
                                 "--format=csv,noheader"], capture_output=True, text=True,
                                timeout=20).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    for line in listed.splitlines():
        name, _, capability = line.rpartition(",")
        try:
            if float(capability) >= 8.0:
                return name.strip()
        except ValueError:
            continue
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
    if precision != AUTO:
        return precision, "as asked"
    gpu = _gpu_bf16()
    if gpu:
        return "bf16", f"auto: the GPU {gpu} computes bf16 natively"
    native = _cpu_bf16_units()
    if native:
        return "bf16", f"auto: the CPU has bf16 matrix units ({', '.join(native)})"
    return "fp32", ("auto: no bf16 matrix units (no GPU of compute capability 8+, no AMX-BF16 "
                    "or AVX512-BF16 on the CPU), where bf16 is emulated and slower")


@dataclasses.dataclass(frozen=True)
class ExecutionPlan:
    """What a training process runs with, and why: config.json's ``plan``.

    Attributes:
        backend: the Keras backend.
        precision: "fp32" or "bf16".
        jit_compile: ``model.compile``'s ``jit_compile`` (a bool).
        reasons: ``{"backend", "precision", "jit_compile"}``, each in words.
    """

    backend: str
    precision: str
    jit_compile: bool
    reasons: dict

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "ExecutionPlan":
        return cls(**values)

    def lines(self) -> list[str]:
        """What the plan says at a run's start, a line per choice."""
        return [f"--backend: {self.backend} ({self.reasons['backend']})",
                f"--precision: {self.precision} ({self.reasons['precision']})",
                f"--jit-compile: {'on' if self.jit_compile else 'off'} "
                f"({self.reasons['jit_compile']})"]


def _auto_backend(precision: str, steps_left: int) -> tuple[str, str]:
    """The backend of ``--backend auto`` and its reason (:func:`training_plan`)."""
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


def _auto_jit(backend: str, steps_left: int, distribute: bool) -> tuple[bool, str]:
    """``--jit-compile auto`` on ``backend`` and its reason (:func:`training_plan`)."""
    if backend == "torch":
        if steps_left >= AUTO_COMPILE_STEPS:
            return True, (f"torch.compile: {steps_left:,} steps left win its compile minutes "
                          "back")
        return False, f"eager: {steps_left:,} steps left, fewer than {AUTO_COMPILE_STEPS:,}"
    if backend == "tensorflow":
        if not _cuda_visible():
            return False, "a TensorFlow graph without XLA on a CPU (Keras' choice)"
        if distribute:
            return False, "no XLA under a tf.distribute strategy (Keras' choice)"
        return True, "XLA on a GPU (Keras' choice)"
    return True, "jax.jit"


def training_plan(precision: str = AUTO, backend: str = AUTO, jit_compile: str = AUTO,
                  steps_left: int = 0, distribute: bool = False) -> ExecutionPlan:
    """The backend, precision and compile a training process runs with: the
    rule of train.py's ``auto`` defaults, decided before Keras is imported.

    * **backend** ``auto``: the backend of Keras when it is already imported,
      else ``KERAS_BACKEND`` when set; PyTorch with torch.compile where it is
      the fastest path that learns as TensorFlow fp32 does (bf16 or auto
      precision, a CPU with AMX-BF16 or AVX512-BF16 units and no GPU, where it
      was measured; torch installed; :data:`BF16_TRAINING_EXACT`; at least
      :data:`AUTO_COMPILE_STEPS` steps left); TensorFlow otherwise.
    * **precision** ``auto``: bf16 where matrix units compute it natively
      (:func:`resolve_precision`) and bf16 training on the backend learns as
      fp32 does (:data:`BF16_TRAINING_EXACT`); fp32, the original's, otherwise.
    * **jit_compile** ``auto``: torch.compile under PyTorch for at least
      :data:`AUTO_COMPILE_STEPS` steps left (a short run or a test stays
      eager); XLA under TensorFlow only on a GPU and without a distribution
      strategy, jax.jit under JAX (Keras' own rule for these two).

    Args:
        precision, backend, jit_compile: the choices (``auto`` or a value).
        steps_left: the steps this process will train.
        distribute: the run trains on all local devices.

    Returns:
        An :class:`ExecutionPlan` whose reasons name the condition that decided.

    Raises:
        RuntimeSettingError: an unknown choice.
    """
    if backend not in (*BACKENDS, AUTO):
        raise RuntimeSettingError(f"unknown backend {backend!r}; choose from "
                                  f"{', '.join(BACKENDS)}, auto")
    if jit_compile not in JIT_COMPILE_CHOICES:
        raise RuntimeSettingError(f"unknown jit_compile {jit_compile!r}; choose from "
                                  f"{', '.join(JIT_COMPILE_CHOICES)}")
    chosen_backend, backend_reason = (_auto_backend(precision, steps_left) if backend == AUTO
                                      else (backend, "as asked"))
    chosen, precision_reason = resolve_precision(precision)
    if precision == AUTO and chosen == "bf16" and not BF16_TRAINING_EXACT.get(chosen_backend):
        chosen, precision_reason = "fp32", (f"auto: bf16 training on {chosen_backend} is not "
                                            "shown to learn as fp32 does (benchmarks/RESULTS.md, "
                                            "Equal learning)")
    jit, jit_reason = (_auto_jit(chosen_backend, steps_left, distribute) if jit_compile == AUTO
                       else (jit_compile == "on", "as asked"))
    return ExecutionPlan(chosen_backend, chosen, jit, {
        "backend": backend_reason, "precision": precision_reason, "jit_compile": jit_reason})


def dtype_policy_name(precision: str) -> str:
    """A model's ``dtype`` policy: "float32" for fp32, "mixed_bfloat16" for bf16.

    Raises:
        RuntimeSettingError: an unknown precision, or an unresolved "auto".
    """
    if precision not in ("fp32", "bf16"):
        raise RuntimeSettingError(f"precision {precision!r} has no dtype policy; give fp32 or "
                                  "bf16 (auto is resolved first, plan.resolve_precision)")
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
