"""Reduced-budget ablation (paper Table 1): ORM on/off, EPIR 0 vs 8, synthetic
light fields on/off, each trained for the same number of steps, scored on the
held-out bottom rows of antinous (the real validation; `--holdout-scenes
antinous` in every variant) and on cotton (reported).

    python -m experiments.ablation.ablation --steps 1500 --filters 128 --out runs/ablation

(The rendered-scene variants of the recorded table ran at commit ``251d79c``;
the photometric, augmentation and scene-share variants at ``259cb70``.)

``--init-weights epi_orm_hci --lr 1e-5`` fine-tunes trained
weights instead of training from scratch; the table then starts with a row
for those weights themselves, scored on the same pixels.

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

from epi_orm_keras.config import MAX_SEED, MAX_STEPS, VAL_BATCH, val_key
from epi_orm_keras.sources import holdout_name

os.environ.setdefault("KERAS_BACKEND", "tensorflow")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

HOLDOUT_KEYS = ("badpix_0.07", "mse_x100")
"""The held-out antinous scores of the table."""

HOLDOUT = holdout_name("antinous")
"""The validation source of those scores."""

VARIANTS = {
    "full": ("full (ORM, EPIR x8, synthetic)", dict(use_orm=True, refocus=8, synthetic=8)),
    "no-orm": ("no ORM (Baseline module)", dict(use_orm=False, refocus=8, synthetic=8)),
    "no-epir": ("EPIR off", dict(use_orm=True, refocus=0, synthetic=8)),
    "no-synthetic": ("no synthetic (antinous only)", dict(use_orm=True, refocus=8, synthetic=0)),
}
"""The variants: (table row, what differs from the paper's recipe)."""


def score_weights(weights: Path, cfg, px, py, gt) -> dict:
    """The starting weights' own row: cotton's pixels and the held-out rows of
    antinous (the pixels every run of ``cfg``'s cache validates on), with their
    BN statistics as saved."""
    from epi_orm_keras import cache, hci, metrics
    from epi_orm_keras.inference import predict_patches
    from epi_orm_keras.validation import validation_logs, validation_pixels
    from epi_orm_keras.weights import load_model_file

    model = load_model_file(weights)
    loaded = cache.load_cache(cfg.cache, model.model_config.input_y_order)
    val_sources = loaded.val
    logs = validation_logs(model, validation_pixels(val_sources, cfg.val_pixels, hci.EVAL_BORDER,
                                                    cfg.seed))
    holdout = {k: logs[val_key(k, HOLDOUT)] for k in HOLDOUT_KEYS}
    pred = predict_patches(model, px, py, batch_size=VAL_BATCH)
    return {**metrics.summarise_errors(pred - gt), "holdout": holdout, "steps": 0}


LIMITS = {"steps": (1, MAX_STEPS), "filters": (1, 1024), "pixels": (1, 10_000_000),
          "seed": (0, MAX_SEED), "lr": (1e-12, 1.0)}
"""The range of each numeric flag."""


def main(argv=None) -> int:
    from epi_orm_keras import plan

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--filters", type=int, default=128,
                        help="128 is the paper's network; 16 filters learned too little in 2,000 steps "
                             "to tell the variants apart")
    parser.add_argument("--pixels", type=int, default=8192)
    parser.add_argument("--precision", choices=plan.PRECISIONS, default="auto")
    parser.add_argument("--out", type=Path, default=Path("runs/ablation"))
    parser.add_argument("--data-dir", default=None)
    parser.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--seed", type=int, default=0, help="seed of the weights and the batch stream")
    parser.add_argument("--init-weights", type=Path, default=None,
                        help="start every variant from these weights (.keras) instead of from scratch")
    parser.add_argument("--lr", type=float, default=1e-4, help="RMSprop learning rate")
    args = parser.parse_args(argv)
    for flag, (low, high) in LIMITS.items():
        if not low <= getattr(args, flag) <= high:
            parser.error(f"--{flag} must be in {low}..{high}, got {getattr(args, flag)}")

    import keras
    import numpy as np

    from epi_orm_keras import data_folder, epi, hci, metrics
    from epi_orm_keras.cache import CacheSettings
    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.inference import predict_patches
    from epi_orm_keras.run_folder import read_log
    from epi_orm_keras.training import TrainConfig, train
    from epi_orm_keras.weights import load_model_file

    args.precision, reason = plan.resolve_precision(args.precision)
    print(f"precision {args.precision} ({reason})")
    keras.mixed_precision.set_dtype_policy(plan.dtype_policy_name(args.precision))
    data_dir = args.data_dir or data_folder.default_data_dir()
    cotton = data_folder.load_scene("cotton", data_dir)
    stacks = epi.stacks_from_light_field(cotton, ModelConfig().patch)
    rng = np.random.default_rng(2020)
    border = hci.EVAL_BORDER
    ys = rng.integers(border, 512 - border, args.pixels)
    xs = rng.integers(border, 512 - border, args.pixels)
    px, py = epi.cut_patch_pairs(stacks, ys, xs)
    gt = cotton.gt_disp[ys, xs]
    summary_file = args.out / "ablation.json"
    # Variants run by earlier calls into the same folder stay in the table.
    results = json.loads(summary_file.read_text())["results"] if summary_file.is_file() else {}
    for key in args.variants:
        name, variant = VARIANTS[key]
        model_cfg = ModelConfig(filters=args.filters, use_orm=variant["use_orm"])
        if args.seed:
            key = f"{key}_seed{args.seed}"
        if args.init_weights:
            key = f"{key}_from_{args.init_weights.stem}_lr{args.lr:g}"
        run_dir = args.out / key
        data = CacheSettings(data_dir=str(data_dir), refocus=variant["refocus"],
                             synthetic=variant["synthetic"], holdout_scenes=("antinous",))
        cfg = TrainConfig(run_dir=str(run_dir), epochs=1, steps_per_epoch=args.steps,
                          val_pixels=4096, checkpoint_every=args.steps, precision=args.precision,
                          seed=args.seed, lr=args.lr,
                          init_weights=str(args.init_weights) if args.init_weights else None,
                          cache=str(args.out / f"cache_r{variant['refocus']}_s{variant['synthetic']}.h5"),
                          data=data, model=model_cfg)
        start = time.perf_counter()
        train(cfg, resume=True, log=lambda *a: None)
        minutes = (time.perf_counter() - start) / 60
        model = load_model_file(run_dir / "last.keras")
        pred = predict_patches(model, px, py, batch_size=VAL_BATCH)
        last = read_log(run_dir / "log.csv")[-1]
        holdout = {k: float(last[val_key(k, HOLDOUT)]) for k in HOLDOUT_KEYS}
        if args.seed:
            name = f"{name}, seed {args.seed}"
        if args.init_weights:
            name = f"{name}, from {args.init_weights.name} at lr {args.lr:g}"
            if args.init_weights.name not in results:
                results[args.init_weights.name] = score_weights(args.init_weights, cfg, px, py, gt)
        results[name] = {**metrics.summarise_errors(pred - gt), "holdout": holdout,
                         "minutes": minutes, "steps": args.steps, "seed": args.seed, "lr": args.lr,
                         "init_weights": str(args.init_weights) if args.init_weights else None,
                         **variant}
        print(name, results[name], flush=True)
        args.out.mkdir(parents=True, exist_ok=True)
        # Written after every variant, so an interrupted ablation keeps the finished ones.
        summary_file.write_text(json.dumps(
            {"date": time.strftime("%Y-%m-%d"), "filters": args.filters, "pixels": args.pixels,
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
