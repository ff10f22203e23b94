"""Reduced-budget ablation (paper Table 1): ORM on/off, EPIR 0 vs 8, synthetic
light fields on/off, the photometric loss on the no-GT scenes on/off,
disparity-preserving augmentations on/off, each
trained for the same number of steps, scored on the held-out bottom rows of
antinous (the real validation; `--holdout-scenes antinous` in every variant)
and on cotton.

    python benchmarks/ablation.py --steps 1500 --filters 128 --out runs/ablation
    python benchmarks/ablation.py --variants full photometric --steps 1200 --filters 64

Cotton is scored on a fixed random set of ``--pixels`` interior pixels (same
set for every variant) to keep the budget small; the figures are BadPix
0.07/0.03/0.01 and MSE*100 over those pixels. Results: ``<out>/ablation.json``
and a Markdown table on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("KERAS_BACKEND", "tensorflow")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

SELFSUP_SCENES = ("greek", "kitchen", "rosemary", "vinyl")

VARIANTS = {
    "full": ("full (ORM, EPIR x8, synthetic)", dict(use_orm=True, refocus=8, synthetic=8)),
    "no-orm": ("no ORM (Baseline module)", dict(use_orm=False, refocus=8, synthetic=8)),
    "no-epir": ("EPIR off", dict(use_orm=True, refocus=0, synthetic=8)),
    "no-synthetic": ("no synthetic (antinous only)", dict(use_orm=True, refocus=8, synthetic=0)),
    "photometric": ("full + photometric loss on greek, kitchen, rosemary, vinyl",
                    dict(use_orm=True, refocus=8, synthetic=8, selfsup=True)),
    "augment": ("full + augmentations (mirror, flip, transpose, gamma, gain, noise)",
                dict(use_orm=True, refocus=8, synthetic=8, augment=True)),
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--filters", type=int, default=128,
                        help="128 is the paper's network; 16 filters learned too little in 2,000 steps "
                             "to tell the variants apart")
    parser.add_argument("--pixels", type=int, default=8192)
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="bf16")
    parser.add_argument("--out", type=Path, default=Path("runs/ablation"))
    parser.add_argument("--data-dir", default=None)
    parser.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--photometric-weight", type=float, nargs="+", default=[1.0],
                        help="one photometric run per weight")
    args = parser.parse_args(argv)

    import keras
    import numpy as np

    from epi_orm_keras import epi, hci, lightfield, metrics
    from epi_orm_keras.cache import CacheSettings
    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.evaluation import predict_batches
    from epi_orm_keras.training import TrainConfig, read_log, train
    from epi_orm_keras.weights import load_model_file

    keras.mixed_precision.set_dtype_policy("mixed_bfloat16" if args.precision == "bf16" else "float32")
    data_dir = args.data_dir or lightfield.default_data_dir()
    cotton = lightfield.load_scene("cotton", data_dir)
    stacks = epi.stacks_from_light_field(cotton)
    rng = np.random.default_rng(2020)
    border = hci.EVAL_BORDER
    ys = rng.integers(border, 512 - border, args.pixels)
    xs = rng.integers(border, 512 - border, args.pixels)
    px, py = epi.cut_patch_pairs(stacks, ys, xs)
    gt = cotton.gt_disp[ys, xs]
    results = {}
    runs = [(key, weight) for key in args.variants
            for weight in (args.photometric_weight if VARIANTS[key][1].get("selfsup") else [0.0])]
    for key, weight in runs:
        name, variant = VARIANTS[key]
        if variant.get("selfsup"):
            name, key = f"{name}, weight {weight:g}", f"{key}_w{weight:g}"
        run_dir = args.out / key
        model_cfg = ModelConfig(filters=args.filters, use_orm=variant["use_orm"])
        selfsup = SELFSUP_SCENES if variant.get("selfsup") else ()
        data = CacheSettings(data_dir=str(data_dir), refocus=variant["refocus"],
                             synthetic=variant["synthetic"], holdout_scenes=("antinous",),
                             selfsup_scenes=selfsup)
        cfg = TrainConfig(run_dir=str(run_dir), epochs=1, steps_per_epoch=args.steps,
                          val_pixels=4096, checkpoint_every=args.steps, precision=args.precision,
                          cache=str(args.out / f"cache_r{variant['refocus']}_s{variant['synthetic']}"
                                    f"{'_selfsup' if selfsup else ''}.h5"),
                          photometric_weight=weight, augment=variant.get("augment", False),
                          data=data, model=model_cfg)
        start = time.perf_counter()
        train(cfg, resume=True, log=lambda *a: None)
        minutes = (time.perf_counter() - start) / 60
        model, _, _ = load_model_file(run_dir / "last.keras")
        pred = predict_batches(model, px, py, batch_size=1024)
        last = read_log(run_dir / "log.csv")[-1]
        holdout = {k: float(last[f"val_antinous_holdout_{k}"])
                   for k in ("badpix_0.07", "mse_x100")}
        results[name] = {**metrics.summarise_errors(pred - gt), "holdout": holdout,
                         "minutes": minutes, **variant}
        print(name, results[name], flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ablation.json").write_text(json.dumps(
        {"date": time.strftime("%Y-%m-%d"), "steps": args.steps, "filters": args.filters, "pixels": args.pixels,
         "precision": args.precision, "results": results}, indent=2))
    print(f"\n| variant ({args.steps} steps, {args.filters} filters) | antinous_holdout BadPix "
          "0.07 | MSE*100 | cotton BadPix 0.07 | 0.03 | 0.01 | MSE*100 |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, r in results.items():
        print(f"| {name} | {r['holdout']['badpix_0.07']:.2f} | {r['holdout']['mse_x100']:.3f} "
              f"| {r['badpix_0.07']:.2f} | {r['badpix_0.03']:.2f} | {r['badpix_0.01']:.2f} "
              f"| {r['mse_x100']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
