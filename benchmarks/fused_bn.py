"""Accuracy with either BN implementation: the same short training run with
Keras' ``BatchNormalization`` and with the fused layer.

    python benchmarks/fused_bn.py [--steps 300] [--filters 128] [--mixed-precision bf16] [--seeds 0 1]

For each seed, both runs start from the same weights and draw the same batches
(sampler seeded with it, over synthetic light fields with exact GT); a second
seed shows how far two runs of one BN layer part anyway. They train with the paper's
recipe (RMSprop 1e-4, MAE, batch 128), then recompute the BN statistics (the
training default) and score held-out synthetic pixels. Printed: the mean
training loss of the first and last 50 steps, validation MAE / BadPix 0.07 /
MSE*100, and the wall time of the training loop.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--filters", type=int, default=128)
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--mixed-precision", choices=("fp32", "bf16"), default="bf16")
    parser.add_argument("--val-pixels", type=int, default=4096)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0],
                        help="batch-stream seeds (the initial weights are the same for all)")
    args = parser.parse_args(argv)
    from epi_orm_keras import runtime

    runtime.select_backend(None)
    import keras

    # A script's own setting: the models it builds and loads compute in this precision.
    keras.config.set_dtype_policy(runtime.dtype_policy_name(args.mixed_precision))

    from epi_orm_keras import cache, epi, sampling, synthetic
    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.model import build_model
    from epi_orm_keras.training import compile_model
    from epi_orm_keras.inference import precise_batch_norm
    from epi_orm_keras.validation import validate, validation_pixels

    size = synthetic.SyntheticConfig(height=256, width=256)
    sources = []
    for seed in (1000, 1001, 1002, 1003):
        lf = synthetic.generate_light_field(seed, size)
        sources.append([cache.CachedSource(lf.name, 0.0, epi.stacks_from_light_field(lf),
                                           lf.gt_disp)])
    val_lf = synthetic.generate_light_field(999999, size, name="synthetic_val")
    val = [[cache.CachedSource(val_lf.name, 0.0, epi.stacks_from_light_field(val_lf),
                               val_lf.gt_disp)]]
    picks = validation_pixels(val, args.val_pixels, 15, 0)
    cfg = ModelConfig(filters=args.filters)
    keras.utils.set_random_seed(0)
    initial = build_model(cfg).get_weights()
    print(f"backend {keras.backend.backend()}, {args.mixed_precision}, {args.filters} filters, "
          f"{args.steps} steps at batch {args.batch}; date {time.strftime('%Y-%m-%d')}")
    for seed, (bn, label) in ((seed, kind) for seed in args.seeds
                              for kind in (("layer", "Keras BN"), ("fused", "fused BN"))):
        model = build_model(cfg, batch_norm=bn)
        model.set_weights(initial)
        compile_model(model, 1e-4)
        rng = np.random.default_rng(seed)
        losses = []
        start = time.perf_counter()
        for _ in range(args.steps):
            px, py, labels = sampling.sample_batch(sources, rng, args.batch)
            losses.append(float(np.asarray(model.train_on_batch([px, py], labels)).reshape(-1)[0]))
        seconds = time.perf_counter() - start
        precise_batch_norm(model, sources, 20, args.batch, 1)
        scores = validate(model, picks)
        print(f"seed {seed}, {label}: train MAE first 50 {np.mean(losses[:50]):.4f}, last 50 "
              f"{np.mean(losses[-50:]):.4f}; val MAE {scores['mae']:.4f}, BadPix 0.07 "
              f"{scores['badpix_0.07']:.2f}, MSE*100 {scores['mse_x100']:.3f}; "
              f"{seconds:.0f} s ({args.steps / seconds:.2f} steps/s)")


if __name__ == "__main__":
    main()
