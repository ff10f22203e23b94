"""One-run speed benchmark: matmul ceilings, model FLOPs, inference and
training throughput in fp32 and bf16, patch cutting and sampling rates, peak RSS.

    python -m benchmarks.speed [--pixels 8192] [--train-steps 10] [--repeats 3]
    python -m benchmarks.speed --skip-inference      # training figures only
    python -m benchmarks.speed --skip-inference --backends tensorflow torch

Training is also timed under every backend that loads (``--backends``), each
in a process of its own (the backend is fixed at Keras' import), compiled
(``jit_compile=True``: XLA, ``torch.compile``, ``jax.jit``) and not (Keras'
default: a TensorFlow graph, PyTorch eager), one line each:
``training <backend> <precision> <compiled|default>: X steps/s``, the first
step's compile time apart.

Training is also timed for a naive port of the original (its first ORM
forms the whole (h w) x (h w) relation and keeps the centre row's block, as
the authors' code does), the yardstick the backend lines are given against.

Each figure is also printed as a ratio to this machine's matmul ceiling.
Inference is timed the way evaluate.py predicts (BN folded into the
convolutions, ``predict_on_batch``), and also with the BN layers kept, as
before/after. Every timing is repeated and the median reported, since this
class of VM varies by ~15% from run to run. Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("KERAS_BACKEND", "tensorflow")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
import psutil  # noqa: E402


CEILING_SIZES = (2048, 4096)
"""Square matrix products (n x n times n x n) the ceilings are measured on."""


def matmul_ceilings(dtype: str, sizes=CEILING_SIZES, repeats: int = 5, warmup: int = 2) -> dict:
    """GFLOP/s of square matrix products in ``dtype`` ("fp32" or "bf16"), each
    way measured: TensorFlow's ``tf.linalg.matmul`` (eager) and a compiled
    Keras ``Dense`` layer through ``predict_on_batch`` (the path the network's
    inference takes). Each is warmed up before ``repeats`` timings; the best
    timing counts, as this VM's speed varies by ~15% between runs.

    Returns:
        ``{(way, n): GFLOP/s}``; the ceiling is their maximum.
    """
    import keras
    import tensorflow as tf

    tf_dtype = tf.bfloat16 if dtype == "bf16" else tf.float32
    found = {}
    rng = np.random.default_rng(0)
    for n in sizes:
        a = tf.constant(rng.random((n, n), np.float32), dtype=tf_dtype)
        b = tf.constant(rng.random((n, n), np.float32), dtype=tf_dtype)
        layer = keras.Sequential([keras.Input((n,)), keras.layers.Dense(
            n, use_bias=False, dtype="bfloat16" if dtype == "bf16" else "float32")])
        x = rng.random((n, n), np.float32)
        ways = {"TensorFlow matmul": lambda: tf.linalg.matmul(a, b).numpy(),
                "compiled Dense": lambda: layer.predict_on_batch(x)}
        for way, run in ways.items():
            for _ in range(warmup):
                run()
            best = 0.0
            for _ in range(repeats):
                t0 = time.perf_counter()
                run()
                best = max(best, 2 * n ** 3 / (time.perf_counter() - t0) / 1e9)
            found[way, n] = best
    return found


def inference_models(trained, fold: bool) -> dict:
    """``{precision: the network evaluate.py predicts with}`` for fp32 and bf16:
    each built in its own dtype policy, as evaluate.py builds it."""
    from epi_orm_keras import plan
    from epi_orm_keras.inference import inference_model

    return {precision: inference_model(trained, fold=fold,
                                       dtype=plan.dtype_policy_name(precision))
            for precision in ("fp32", "bf16")}


def model_flops(model) -> float:
    """FLOPs per pixel (one patch pair), counted from the layers: 2 per MAC of
    each convolution and of each ORM relation product."""
    import keras

    from epi_orm_keras.layers import OrientedRelation

    total = 0
    for layer in model.layers:
        if isinstance(layer, keras.layers.Conv2D):
            kh, kw, cin, cout = layer.kernel.shape
            _, h, w, _ = layer.output.shape
            total += 2 * kh * kw * cin * cout * h * w
        elif isinstance(layer, OrientedRelation):
            _, h, w, f = layer.input[1].shape
            rows = w if layer.crop_centre_row else h * w
            total += 2 * rows * h * w * f
    return float(total)


def time_inference(model, px, py, batch: int, repeats: int) -> float:
    """Median pixels/s of :func:`inference.predict_patches` over ``repeats`` runs."""
    from epi_orm_keras.inference import predict_patches

    predict_patches(model, px[:batch], py[:batch], batch)
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        predict_patches(model, px, py, batch)
        rates.append(px.shape[0] / (time.perf_counter() - t0))
    return float(np.median(rates))


def time_training(model, sample, steps: int, batch: int, repeats: int) -> float:
    """Median steps/s of ``train_on_batch`` (fresh batches from ``sample(batch)``) over
    ``repeats`` runs."""
    px, py, y = sample(batch)
    model.train_on_batch([px, py], y)
    model.train_on_batch([px, py], y)
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            px, py, y = sample(batch)
            model.train_on_batch([px, py], y)
        rates.append(steps / (time.perf_counter() - t0))
    return float(np.median(rates))


def naive_port(cfg, dtype=None):
    """The network as the original computes it (:class:`FullRelation` in the
    first ORM) with this project's layer names, so weights copy across.

    Returns:
        An uncompiled :class:`epi_orm_keras.model.EPIORM`.
    """
    from epi_orm_keras import model as model_module

    plain = model_module.OrientedRelation
    model_module.OrientedRelation = full_relation_class()
    try:
        return model_module.build_model(cfg, dtype=dtype)
    finally:
        model_module.OrientedRelation = plain


def full_relation_class():
    """:class:`~epi_orm_keras.layers.OrientedRelation` computed the original's
    way: R = u v^T over all h w positions, then the centre row's w rows of R
    transposed to (h, w, w); the same numbers with about h times the FLOPs."""
    from keras import ops

    from epi_orm_keras.layers import OrientedRelation

    class FullRelation(OrientedRelation):
        def call(self, inputs):
            if not self.crop_centre_row:
                return super().call(inputs)
            x, u, v = inputs
            _, height, width, filters = ops.shape(u)
            u_flat = ops.reshape(u, (-1, height * width, filters))
            v_flat = ops.reshape(v, (-1, height * width, filters))
            relation = ops.einsum("bpf,bqf->bpq", u_flat, v_flat)            # (B, hw, hw)
            centre = (height // 2) * width
            rows = ops.transpose(relation[:, centre:centre + width], (0, 2, 1))  # (B, hw, w)
            relation = ops.reshape(rows, (-1, height, width, width))
            return ops.concatenate([x, ops.cast(ops.relu(relation), x.dtype)], axis=-1)

    return FullRelation


TRAIN_MODES = {"default": "auto", "compiled": True}
"""``jit_compile`` of each timed training mode."""


def backend_training(backend: str, steps: int, batch: int, repeats: int, filters: int,
                     modes=tuple(TRAIN_MODES)) -> list:
    """Training lines of ``backend`` from a process of its own (one backend per process).

    Returns:
        The child's ``training ...`` lines, or one line saying why it did not run.
    """
    import subprocess
    import sys

    command = [sys.executable, "-m", "benchmarks.speed", "--train-child", backend,
               "--train-steps", str(steps), "--train-batch", str(batch), "--repeats",
               str(repeats), "--filters", str(filters), "--modes", *modes]
    done = subprocess.run(command, capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parents[1],
                          env={**os.environ, "KERAS_BACKEND": backend})
    lines = [line for line in done.stdout.splitlines() if line.startswith("training ")]
    if done.returncode or not lines:
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return [f"training {backend}: not timed ({tail[:200]})"]
    return lines


def against_naive(line: str, naive_rates: dict) -> str:
    """A ``training <backend> <precision> <mode>: X steps/s ...`` line with its
    ratio to the naive port's steps/s in the same precision appended."""
    import re

    found = re.match(r"training \S+ (fp32|bf16) \S+: ([0-9.]+) steps/s", line)
    if not found or not naive_rates.get(found[1]):
        return line
    return f"{line}; {float(found[2]) / naive_rates[found[1]]:.2f}x the naive port"


def _train_child(args) -> int:
    """``--train-child``: time training in this process's backend, each
    precision and mode, and print one line each."""
    from epi_orm_keras import backends, plan

    backends.select_backend(args.train_child)
    import keras

    from epi_orm_keras import cache, epi, sampling, synthetic
    from epi_orm_keras.config import ModelConfig, PatchConfig
    from epi_orm_keras.model import build_model
    from epi_orm_keras.optimizer import compile_model

    lf = synthetic.generate_light_field(0, synthetic.SyntheticConfig(height=128, width=128))
    stacks = epi.stacks_from_light_field(lf, PatchConfig())
    scene = cache.CachedScene.from_stacks("synthetic_0", stacks, lf.gt_disp)
    rng = np.random.default_rng(0)
    for precision in ("fp32", "bf16"):
        for mode in args.modes:
            keras.utils.set_random_seed(0)
            model = build_model(ModelConfig(filters=args.filters),
                                dtype=plan.dtype_policy_name(precision))
            compile_model(model, 1e-4, jit_compile=TRAIN_MODES[mode])
            px, py, y = sampling.sample_batch([scene], rng, args.train_batch)
            t0 = time.perf_counter()
            model.train_on_batch([px, py], y)
            first = time.perf_counter() - t0
            rate = time_training(model, lambda b: sampling.sample_batch([scene], rng, b),
                                 args.train_steps, args.train_batch, args.repeats)
            print(f"training {args.train_child} {precision} {mode}: {rate:.2f} steps/s at "
                  f"batch {args.train_batch} (first step {first:.1f} s: compile "
                  f"{max(first - 1 / rate, 0):.1f} s)", flush=True)
    return 0


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pixels", type=int, default=8192, help="pixels per inference timing")
    parser.add_argument("--batch", type=int, default=512,
                        help="inference batch size (evaluate.py's default)")
    parser.add_argument("--train-steps", type=int, default=10, help="steps per training timing")
    parser.add_argument("--repeats", type=int, default=3, help="timings per figure (median)")
    parser.add_argument("--train-batch", type=int, default=128)
    parser.add_argument("--filters", type=int, default=128)
    parser.add_argument("--skip-inference", action="store_true", help="time training only")
    parser.add_argument("--backends", nargs="*", default=["tensorflow", "torch", "jax"],
                        help="backends whose training is timed, each in its own process "
                             "(none: skip)")
    parser.add_argument("--modes", nargs="+", default=list(TRAIN_MODES), choices=TRAIN_MODES,
                        help="training modes timed per backend")
    parser.add_argument("--train-child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.train_child:
        return _train_child(args)
    from epi_orm_keras import backends, plan

    backends.select_backend(None)
    import keras

    from epi_orm_keras import cache, epi, sampling, synthetic
    from epi_orm_keras.config import ModelConfig, PatchConfig
    from epi_orm_keras.model import build_model
    from epi_orm_keras.optimizer import compile_model

    print(f"machine: {platform.machine()}, {psutil.cpu_count()} cores; backend "
          f"{keras.backend.backend()}; keras {keras.__version__}; date {time.strftime('%Y-%m-%d')}")
    ceiling = {}
    for precision in ("fp32", "bf16"):
        found = matmul_ceilings(precision)
        for (way, n), rate in found.items():
            print(f"matmul {precision} {way} {n}^2: {rate:,.0f} GFLOP/s")
        ceiling[precision] = max(found.values())
    print(f"matmul ceiling: fp32 {ceiling['fp32']:.0f} GFLOP/s, bf16 {ceiling['bf16']:.0f} GFLOP/s")

    lf = synthetic.generate_light_field(0)
    stacks = epi.stacks_from_light_field(lf, PatchConfig())
    rng = np.random.default_rng(0)
    ys = rng.integers(0, 512, args.pixels)
    xs = rng.integers(0, 512, args.pixels)
    t0 = time.perf_counter()
    px, py = epi.cut_patch_pairs(stacks, ys, xs)
    cut_rate = args.pixels / (time.perf_counter() - t0)
    print(f"patch cutting: {cut_rate:,.0f} pairs/s")

    cfg = ModelConfig(filters=args.filters)
    keras.utils.set_random_seed(0)
    trained = build_model(cfg)
    flops = model_flops(trained)
    print(f"model: {trained.count_params():,} parameters, {flops / 1e9:.3f} GFLOP per pixel")
    results = {}
    for fold in (() if args.skip_inference else (False, True)):
        label = "BN folded (evaluate.py)" if fold else "BN kept"
        for precision, model in inference_models(trained, fold).items():
            rate = time_inference(model, px, py, args.batch, args.repeats)
            achieved = rate * flops / 1e9
            results[fold, precision] = rate
            print(f"inference {precision}, {label}: {rate:,.0f} pixels/s ({achieved:.0f} GFLOP/s "
                  f"= {achieved / ceiling[precision]:.0%} of the {precision} ceiling); 512x512 "
                  f"scene in {512 * 512 / rate:.0f} s")
        print(f"bf16 / fp32 inference, {label}: "
              f"{results[fold, 'bf16'] / results[fold, 'fp32']:.2f}x")

    source = cache.CachedScene.from_stacks("synthetic_0", stacks, lf.gt_disp)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(50):
        sampling.sample_batch([source], rng, args.train_batch)
    sample_rate = 50 / (time.perf_counter() - t0)
    print(f"sampler: {sample_rate:,.0f} batches/s of {args.train_batch}")
    train_rates = {}
    for precision in ("fp32", "bf16"):
        keras.utils.set_random_seed(0)
        model = build_model(cfg, dtype=plan.dtype_policy_name(precision))
        compile_model(model, 1e-4)
        rate = time_training(model, lambda b: sampling.sample_batch([source], rng, b),
                             args.train_steps, args.train_batch, args.repeats)
        train_rates[precision] = rate
        # forward + backward ~ 3x the forward FLOPs
        achieved = rate * args.train_batch * 3 * model_flops(model) / 1e9
        print(f"training {precision}: {rate:.2f} steps/s at batch {args.train_batch} "
              f"(~{achieved:.0f} GFLOP/s = {achieved / ceiling[precision]:.0%} of the "
              f"ceiling); sampler is {sample_rate / rate:.0f}x faster than a step")
    print(f"bf16 / fp32 training: {train_rates['bf16'] / train_rates['fp32']:.2f}x")
    naive_rates = {}
    for precision in ("fp32", "bf16"):
        keras.utils.set_random_seed(0)
        model = naive_port(cfg, dtype=plan.dtype_policy_name(precision))
        compile_model(model, 1e-4)
        naive_rates[precision] = time_training(
            model, lambda b: sampling.sample_batch([source], rng, b), args.train_steps,
            args.train_batch, args.repeats)
        print(f"training naive port {precision}: {naive_rates[precision]:.2f} steps/s at batch "
              f"{args.train_batch}; this project's TensorFlow step is "
              f"{train_rates[precision] / naive_rates[precision]:.2f}x")
    for backend in args.backends:
        for line in backend_training(backend, args.train_steps, args.train_batch,
                                     args.repeats, args.filters, args.modes):
            print(against_naive(line, naive_rates), flush=True)
    peak = psutil.Process().memory_info().rss
    try:
        import resource

        peak = max(peak, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
    except ImportError:
        pass
    print(f"peak RSS: {peak / 2**30:.2f} GiB")


if __name__ == "__main__":
    raise SystemExit(main())
