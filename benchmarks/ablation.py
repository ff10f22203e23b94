"""Reduced-budget ablation (paper Table 1): ORM on/off, EPIR 0 vs 8, synthetic
light fields on/off, each trained for the same number of steps, scored on
cotton.

    python benchmarks/ablation.py --steps 1500 --filters 128 --out runs/ablation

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

VARIANTS = {
    "full (ORM, EPIR x8, synthetic)": dict(use_orm=True, refocus=8, synthetic=8),
    "no ORM (Baseline module)": dict(use_orm=False, refocus=8, synthetic=8),
    "EPIR off": dict(use_orm=True, refocus=0, synthetic=8),
    "no synthetic (antinous only)": dict(use_orm=True, refocus=8, synthetic=0),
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
    args = parser.parse_args(argv)

    import keras
    import numpy as np

    from epi_orm_keras import epi, hci, lightfield, metrics
    from epi_orm_keras.cache import CacheSettings
    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.evaluation import predict_batches
    from epi_orm_keras.training import TrainConfig, train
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
    for name, variant in VARIANTS.items():
        run_dir = args.out / name.split(" (")[0].replace(" ", "_")
        model_cfg = ModelConfig(filters=args.filters, use_orm=variant["use_orm"])
        data = CacheSettings(data_dir=str(data_dir), refocus=variant["refocus"],
                             synthetic=variant["synthetic"])
        cfg = TrainConfig(run_dir=str(run_dir), epochs=1, steps_per_epoch=args.steps,
                          val_pixels=2048, checkpoint_every=args.steps, precision=args.precision,
                          cache=str(args.out / f"cache_r{variant['refocus']}_s{variant['synthetic']}.h5"),
                          data=data, model=model_cfg)
        start = time.perf_counter()
        train(cfg, resume=True, log=lambda *a: None)
        minutes = (time.perf_counter() - start) / 60
        model, _, _ = load_model_file(run_dir / "last.keras")
        pred = predict_batches(model, px, py, batch_size=1024)
        results[name] = {**metrics.summarise_errors(pred - gt), "minutes": minutes, **variant}
        print(name, results[name], flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ablation.json").write_text(json.dumps(
        {"steps": args.steps, "filters": args.filters, "pixels": args.pixels,
         "precision": args.precision, "results": results}, indent=2))
    print(f"\n| variant ({args.steps} steps, {args.filters} filters) | BadPix 0.07 | 0.03 | 0.01 | MSE*100 |")
    print("| --- | --- | --- | --- | --- |")
    for name, r in results.items():
        print(f"| {name} | {r['badpix_0.07']:.2f} | {r['badpix_0.03']:.2f} | {r['badpix_0.01']:.2f} "
              f"| {r['mse_x100']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
