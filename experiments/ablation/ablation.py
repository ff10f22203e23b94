"""Reduced-budget ablation (paper Table 1): ORM on/off, EPIR 0 vs 8, synthetic
light fields on/off, rendered light fields in place of and beside the
synthetic planes, each trained for the same number of steps, scored on the
held-out bottom rows of antinous (the real validation; `--holdout-scenes
antinous` in every variant) and on cotton (reported).

    python -m experiments.ablation.ablation --steps 1500 --filters 128 --out runs/ablation
    python -m experiments.ablation.ablation --variants rendered-8 rendered rendered+synthetic \
        --render-dir renders --steps 1500 --out runs/ablation18

The rendered variants take the scene folders of ``--render-dir`` (written by
the frozen rendered-scenes study, EXPERIMENTS.md) as ``--extra-scenes``: ``rendered-8``
the first 8 (as many as the synthetic planes), ``rendered`` all of them, both
in place of the planes; ``rendered+synthetic`` all of them beside the 8
planes. (The photometric, augmentation and scene-share variants of the
recorded tables ran at commit ``259cb70``.)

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

from epi_orm_keras.config import MAX_SEED, MAX_STEPS, VAL_BATCH
from experiments import checks

os.environ.setdefault("KERAS_BACKEND", "tensorflow")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

HOLDOUT_KEYS = ("badpix_0.07", "mse_x100")
"""The held-out antinous scores of the table."""

VARIANTS = {
    "full": ("full (ORM, EPIR x8, synthetic)", dict(use_orm=True, refocus=8, synthetic=8)),
    "no-orm": ("no ORM (Baseline module)", dict(use_orm=False, refocus=8, synthetic=8)),
    "no-epir": ("EPIR off", dict(use_orm=True, refocus=0, synthetic=8)),
    "no-synthetic": ("no synthetic (antinous only)", dict(use_orm=True, refocus=8, synthetic=0)),
    "rendered-8": ("8 rendered light fields in place of the synthetic planes",
                   dict(use_orm=True, refocus=8, synthetic=0, rendered=8)),
    "rendered": ("all rendered light fields in place of the synthetic planes",
                 dict(use_orm=True, refocus=8, synthetic=0, rendered="all")),
    "rendered+synthetic": ("all rendered light fields beside the 8 synthetic planes",
                           dict(use_orm=True, refocus=8, synthetic=8, rendered="all")),
}
"""The variants (the photometric, augmentation and scene-share variants of the
recorded tables were run at commit 259cb70; their options now
live in experiments/ or were deleted, RESULTS.md "Options tried")."""


def rendered_subset(render_dir: Path, count, out: Path) -> tuple[Path, int]:
    """A folder of the rendered scenes one variant trains on.

    Args:
        render_dir: folder of rendered scene folders (those with GT count,
            found as the cache finds them).
        count: ``"all"`` or how many of them, in name order.
        out: the ablation's output folder; a subset lives in
            ``out/renders_<count>`` as symbolic links.

    Returns:
        (folder, n): ``render_dir`` itself for ``"all"``, else the subset
        folder; n, the number of scenes in it.

    Raises:
        SystemExit: fewer scenes than ``count``.
    """
    from epi_orm_keras.hci import GT_FILE

    scenes = sorted(p for p in Path(render_dir).iterdir() if (p / GT_FILE).is_file())
    if count == "all":
        return render_dir, len(scenes)
    if len(scenes) < count:
        raise SystemExit(f"--render-dir {render_dir}: {len(scenes)} rendered scenes, the variant needs {count}")
    subset = out / f"renders_{count}"
    subset.mkdir(parents=True, exist_ok=True)
    for scene in scenes[:count]:
        link = subset / scene.name
        if not link.exists():
            link.symlink_to(scene.resolve(), target_is_directory=True)
    return subset, count


def score_weights(weights: Path, cfg, px, py, gt) -> dict:
    """The starting weights' own row: cotton's pixels and the held-out rows of
    antinous (the pixels every run of ``cfg``'s cache validates on), with their
    BN statistics as saved."""
    from epi_orm_keras import cache, hci, metrics
    from epi_orm_keras.inference import predict_batches
    from epi_orm_keras.validation import validation_logs, validation_pixels
    from epi_orm_keras.weights import load_model_file

    model = load_model_file(weights)
    loaded = cache.load_cache(cfg.cache, model.model_config.input_y_order)
    val_sources = loaded.val
    logs = validation_logs(model, validation_pixels(val_sources, cfg.val_pixels, hci.EVAL_BORDER,
                                                    cfg.seed))
    holdout = {k: logs[f"val_antinous_holdout_{k}"] for k in HOLDOUT_KEYS}
    pred = predict_batches(model, px, py, batch_size=VAL_BATCH)
    return {**metrics.summarise_errors(pred - gt), "holdout": holdout, "steps": 0}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=checks.bounded(int, 1, MAX_STEPS), default=1500)
    parser.add_argument("--filters", type=checks.bounded(int, 1, 1024), default=128,
                        help="128 is the paper's network; 16 filters learned too little in 2,000 steps "
                             "to tell the variants apart")
    parser.add_argument("--pixels", type=checks.bounded(int, 1, 10_000_000), default=8192)
    checks.add_precision_argument(parser)
    parser.add_argument("--out", type=Path, default=Path("runs/ablation"))
    parser.add_argument("--data-dir", default=None)
    parser.add_argument("--variants", nargs="+", choices=sorted(VARIANTS),
                        default=[k for k, (_, v) in VARIANTS.items() if "rendered" not in v],
                        help="variants to run (default: those without rendered scenes)")
    parser.add_argument("--render-dir", type=Path, default=None,
                        help="rendered scene folders for the rendered variants")
    parser.add_argument("--seed", type=checks.bounded(int, 0, MAX_SEED), default=0, help="seed of the weights and the batch stream")
    parser.add_argument("--init-weights", type=Path, default=None,
                        help="start every variant from these weights (.keras) instead of from scratch")
    parser.add_argument("--lr", type=checks.bounded(float, 1e-12, 1.0), default=1e-4, help="RMSprop learning rate")
    args = parser.parse_args(argv)
    if args.render_dir is None and any("rendered" in VARIANTS[k][1] for k in args.variants):
        parser.error("the rendered variants need --render-dir")

    import keras
    import numpy as np

    from epi_orm_keras import epi, hci, lightfield, metrics
    from epi_orm_keras.cache import CacheSettings
    from epi_orm_keras.config import ModelConfig
    from epi_orm_keras.inference import predict_batches
    from epi_orm_keras.run_folder import read_log
    from epi_orm_keras.training import TrainConfig, train
    from epi_orm_keras.weights import load_model_file

    from epi_orm_keras import runtime

    args.precision = checks.resolve_precision(args.precision)
    keras.mixed_precision.set_dtype_policy(runtime.dtype_policy_name(args.precision))
    data_dir = args.data_dir or lightfield.default_data_dir()
    cotton = lightfield.load_scene("cotton", data_dir)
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
        rendered = variant.get("rendered")
        extra, n_rendered = (), 0
        if rendered:
            folder, n_rendered = rendered_subset(args.render_dir, rendered, args.out)
            extra = tuple(str(p) for p in sorted(Path(folder).iterdir()) if p.is_dir())
        data = CacheSettings(data_dir=str(data_dir), refocus=variant["refocus"],
                             synthetic=variant["synthetic"], holdout_scenes=("antinous",),
                             extra_scenes=extra)
        cfg = TrainConfig(run_dir=str(run_dir), epochs=1, steps_per_epoch=args.steps,
                          val_pixels=4096, checkpoint_every=args.steps, precision=args.precision,
                          seed=args.seed, lr=args.lr,
                          init_weights=str(args.init_weights) if args.init_weights else None,
                          cache=str(args.out / f"cache_r{variant['refocus']}_s{variant['synthetic']}"
                                    f"{f'_rendered{n_rendered}' if rendered else ''}.h5"),
                          data=data, model=model_cfg)
        start = time.perf_counter()
        train(cfg, resume=True, log=lambda *a: None)
        minutes = (time.perf_counter() - start) / 60
        model = load_model_file(run_dir / "last.keras")
        pred = predict_batches(model, px, py, batch_size=VAL_BATCH)
        last = read_log(run_dir / "log.csv")[-1]
        holdout = {k: float(last[f"val_antinous_holdout_{k}"]) for k in HOLDOUT_KEYS}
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
        if rendered:
            results[name]["rendered_scenes"] = n_rendered
        print(name, results[name], flush=True)
        args.out.mkdir(parents=True, exist_ok=True)
        # Written after every variant, so an interrupted ablation keeps the finished ones.
        summary_file.write_text(json.dumps(
            {"date": time.strftime("%Y-%m-%d"), "filters": args.filters, "pixels": args.pixels,
             "render_dir": str(args.render_dir) if args.render_dir else None,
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
