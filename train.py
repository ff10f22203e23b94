"""Train EPI-ORM with the paper's recipe (RMSprop 1e-4, MAE, batch 128,
5,000 steps per epoch, EPIR x8) from the offline patch cache.

Examples:
    python train.py                                   # paper defaults, additional/ scenes
    python train.py --synthetic 16 --mixed-precision bf16 --run-dir runs/hci
    python train.py --run-dir runs/hci --resume       # continue an interrupted run
    python train.py --run-dir runs/hci --resume --lr 1e-5   # continue at a lower rate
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
    p.add_argument("--init-weights", default=None, help="start from these .weights.h5")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint")
    return p.parse_args(argv)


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
    if args.bn_batches < 0:
        print(f"error: --bn-batches must be >= 0, got {args.bn_batches}", file=sys.stderr)
        return 2
    from epi_orm_keras import runtime

    backend = runtime.select_backend(args.backend)
    if args.cpu_devices:
        _split_cpu(backend, args.cpu_devices)
    from epi_orm_keras import cache, io
    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.training import TrainConfig, train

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
        init_weights=args.init_weights, bn_batches=args.bn_batches,
        model=ModelConfig(filters=args.filters, use_orm=not args.no_orm).to_dict())
    try:
        result = train(cfg, resume=args.resume)
    except (cache.CacheError, io.LightFieldError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"step {result['step']}, best val BadPix0.07 {result['best_badpix']}; run in {cfg.run_dir}")
    return 130 if result["interrupted"] else 0


if __name__ == "__main__":
    sys.exit(main())
