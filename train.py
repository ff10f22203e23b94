"""Train EPI-ORM with the paper's recipe (RMSprop 1e-4, MAE, batch 128,
5,000 steps per epoch, EPIR x8) from the offline patch cache.

Examples:
    python train.py                                   # paper defaults, additional/ scenes
    python train.py --synthetic 16 --mixed-precision bf16 --run-dir runs/hci
    python train.py --run-dir runs/hci --resume       # continue an interrupted run
    python train.py --run-dir runs/hci --resume --lr 1e-5   # continue at a lower rate
    python train.py --run-dir runs/hci --overwrite    # delete the run there, start again
    python train.py --filters 16 --steps 300 --steps-per-epoch 100 --synthetic 2
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run-dir", default="runs/epi_orm", help="output folder of this run")
    p.add_argument("--data-dir", type=Path, default=None,
                   help="HCI root; training uses additional/* with GT (default $EPI_ORM_DATA)")
    p.add_argument("--cache", default=None, help="patch cache file (default <run-dir>/cache.h5)")
    p.add_argument("--epochs", type=int, default=150)
    p.add_argument("--steps-per-epoch", type=int, default=5000)
    p.add_argument("--steps", type=int, default=None, help="total steps (default epochs x steps per epoch)")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--lr", type=float, default=None,
                   help="RMSprop learning rate (default 1e-4; with --resume: the run's own, "
                        "and a new value takes effect from the resumed step)")
    p.add_argument("--refocus", type=int, default=8, help="EPIR levels per scene (0 = off)")
    p.add_argument("--synthetic", type=int, default=0, help="synthetic training light fields")
    p.add_argument("--synthetic-size", type=int, nargs=2, default=(512, 512), metavar=("H", "W"))
    p.add_argument("--val-scenes", nargs="+", default=["synthetic"],
                   help="validation sources: 'synthetic' (held-out synthetic scene) or scene names")
    p.add_argument("--val-pixels", type=int, default=8192, help="validation pixels per scene (0 = all)")
    p.add_argument("--filters", type=int, default=128)
    p.add_argument("--no-orm", action="store_true", help="the paper's Baseline (no ORM)")
    p.add_argument("--mixed-precision", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", choices=("tensorflow", "jax", "torch"), default=None)
    p.add_argument("--distribute", action="store_true",
                   help="all local devices: MirroredStrategy (TF) / DataParallel (JAX)")
    p.add_argument("--cpu-devices", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--checkpoint-every", type=int, default=500, help="steps between checkpoints")
    p.add_argument("--bn-batches", type=int, default=100,
                   help="training batches over which BN statistics are recomputed before each "
                        "validation (0 = the original's moving averages)")
    p.add_argument("--fused-bn", action="store_true",
                   help="BN through TensorFlow's fused kernel (faster; same weights files; its "
                        "bf16 training is not yet shown to match Keras' BN, benchmarks/RESULTS.md)")
    p.add_argument("--init-weights", default=None, help="start from these .weights.h5")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --run-dir from its newest complete checkpoint")
    p.add_argument("--overwrite", action="store_true",
                   help="delete the run in --run-dir (not its cache) and start a new one")
    args = p.parse_args(argv)
    for flag, minimum in (("epochs", 1), ("steps_per_epoch", 1), ("steps", 1), ("batch_size", 1),
                          ("checkpoint_every", 1), ("filters", 1), ("refocus", 0),
                          ("synthetic", 0), ("val_pixels", 0), ("bn_batches", 0),
                          ("cpu_devices", 0)):
        value = getattr(args, flag)
        if value is not None and value < minimum:
            p.error(f"--{flag.replace('_', '-')} must be >= {minimum}, got {value}")
    if args.lr is not None and not args.lr > 0:
        p.error(f"--lr must be > 0, got {args.lr}")
    if min(args.synthetic_size) < 2 * 15 + 1:
        p.error(f"--synthetic-size must be at least 31x31 (patch and evaluation border), got "
                f"{args.synthetic_size[0]}x{args.synthetic_size[1]}")
    if args.resume and args.overwrite:
        p.error("--resume and --overwrite exclude each other")
    return args


def _check_paths(args) -> str | None:
    """An error message for a path that cannot work, before any heavy work."""
    from epi_orm_keras import io

    try:
        io.given_data_dir(args.data_dir)
        io.check_output_dir(args.run_dir, "--run-dir")
    except (io.LightFieldError, OSError) as exc:
        return str(exc)
    if args.init_weights and not Path(args.init_weights).is_file():
        return f"--init-weights {args.init_weights}: file not found"
    if args.cache and Path(args.cache).is_dir():
        return f"--cache {args.cache}: is a folder, expected a file path"
    return None


def _split_cpu(backend: str, count: int) -> None:
    """Split the CPU into ``count`` logical devices (for --distribute tests)."""
    if backend == "jax":
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                                   + f" --xla_force_host_platform_device_count={count}")
    elif backend == "tensorflow":
        import tensorflow as tf

        cpu = tf.config.list_physical_devices("CPU")[0]
        tf.config.set_logical_device_configuration(
            cpu, [tf.config.LogicalDeviceConfiguration() for _ in range(count)])


def _saved_lr(run_dir: Path, resume: bool) -> float:
    """The learning rate a resumed run was last started with, else the paper's."""
    import json

    from epi_orm_keras.training import TrainConfig

    saved = run_dir / "config.json"
    if resume and saved.is_file():
        try:
            return float(json.loads(saved.read_text())["lr"])
        except (ValueError, KeyError, TypeError) as exc:
            raise SystemExit(f"error: {saved}: no readable 'lr' ({exc!r}); pass --lr") from exc
    return TrainConfig.lr


def main(argv=None) -> int:
    args = parse_args(argv)
    problem = _check_paths(args)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    from epi_orm_keras import runtime

    backend = runtime.select_backend(args.backend)
    if args.cpu_devices:
        _split_cpu(backend, args.cpu_devices)
    from epi_orm_keras import cache, io
    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.training import RunFolderError, TrainConfig, train

    runtime.set_precision(args.mixed_precision)
    data_dir = args.data_dir or io.default_data_dir()
    lr = args.lr if args.lr is not None else _saved_lr(Path(args.run_dir), args.resume)
    cfg = TrainConfig(
        run_dir=args.run_dir, data_dir=str(data_dir) if data_dir else None, cache=args.cache,
        epochs=args.epochs, steps_per_epoch=args.steps_per_epoch, total_steps=args.steps,
        batch_size=args.batch_size, lr=lr, refocus=args.refocus, synthetic=args.synthetic,
        synthetic_size=tuple(args.synthetic_size), val_scenes=tuple(args.val_scenes),
        val_pixels=args.val_pixels, seed=args.seed, precision=args.mixed_precision,
        backend=backend, distribute=args.distribute, checkpoint_every=args.checkpoint_every,
        init_weights=args.init_weights, bn_batches=args.bn_batches, fused_bn=args.fused_bn,
        model=ModelConfig(filters=args.filters, use_orm=not args.no_orm).to_dict())
    try:
        result = train(cfg, resume=args.resume, overwrite=args.overwrite)
    except (cache.CacheError, io.LightFieldError, RunFolderError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"step {result['step']}, best val BadPix0.07 {result['best_badpix']}; run in {cfg.run_dir}")
    return 130 if result["interrupted"] else 0


if __name__ == "__main__":
    sys.exit(main())
