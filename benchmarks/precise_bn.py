"""Validation scores of saved weights with their BN moving averages and after
recomputing the BN statistics over training batches ("precise BN",
``inference.recompute_batch_norm``; README, deviations).

    python -m benchmarks.precise_bn --weights runs/hci/last.keras --cache runs/hci/cache.h5

Scores the same validation pixels as train.py (``training.validation_pixels``
with the run's --val-pixels and --seed) and prints, for each batch count,
BadPix 0.07 / MSE*100 and the mean signed error (a global offset shows there).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", required=True, help="a .keras model (or a Keras-2 .hdf5)")
    p.add_argument("--cache", required=True, help="the run's patch cache (training + validation sources)")
    p.add_argument("--batches", type=int, nargs="+", default=[25, 100, 400],
                   help="BN batch counts to try, each recomputed from the saved weights")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--val-pixels", type=int, default=4096)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mixed-precision", choices=("fp32", "bf16"), default="bf16")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("KERAS_BACKEND", "tensorflow")
    import numpy as np

    from epi_orm_keras import cache, hci, metrics, plan

    import keras

    # A script's own setting: the models it builds and loads compute in this precision.
    keras.config.set_dtype_policy(plan.dtype_policy_name(args.mixed_precision))
    from epi_orm_keras.validation import precise_batch_norm, validation_errors, validation_pixels
    from epi_orm_keras.weights import load_model_file

    order = load_model_file(args.weights).model_config.input_y_order
    loaded = cache.load_cache(args.cache, order)
    train_sources = loaded.train

    val_sources = loaded.val
    picks = validation_pixels(val_sources, args.val_pixels, hci.EVAL_BORDER, args.seed)

    def score(model) -> str:
        err = validation_errors(model, picks)
        r = metrics.summarise_errors(err)
        return (f"BadPix0.07 {r['badpix_0.07']:6.2f}  MSE*100 {r['mse_x100']:7.3f}  "
                f"mean error {float(np.mean(err)):+.4f}")

    print(f"machine {platform.machine()}, {os.cpu_count()} CPUs; date {time.strftime('%Y-%m-%d')}; "
          f"{args.weights}, {args.mixed_precision}")
    model = load_model_file(args.weights)
    print(f"{'moving averages (as saved)':>28}: {score(model)}")
    for count in args.batches:
        model = load_model_file(args.weights)
        start = time.perf_counter()
        precise_batch_norm(model, train_sources, count, args.batch_size, args.seed)
        took = time.perf_counter() - start
        print(f"{f'recomputed, {count} batches':>28}: {score(model)}  ({took:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
