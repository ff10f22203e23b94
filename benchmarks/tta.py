"""Test-time symmetries (``evaluate.py --tta``): the 8 disparity-preserving
symmetries of the light field (mirror, flip, transpose and their products),
each predicted and the predictions combined per pixel.

Scored on the validation pixels the training runs use (seed 0: 8,192 of
``synthetic_val`` and 8,192 of ``antinous_holdout``, antinous' bottom 128 rows)
and, reported only, on cotton's every-5th pixel sample (9,409
pixels). For every weights file: each symmetry alone, the mean and the median
of all 8, and the mean of the 4 without the transpose.

    python -m benchmarks.tta --weights epi_orm_hci runs/long17/last.keras \
        --out runs/tta
    python -m benchmarks.tta --weights epi_orm_hci --pixels 0 \
        --only antinous_holdout --out runs/tta_holdout_all     # every held-out pixel

Results: ``<out>/tta.json`` (written after every weights file) and a Markdown
table on stdout.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from epi_orm_keras.config import VAL_BATCH

COMBINATIONS = ("identity", "mean of 8", "median of 8", "mean of 4 (no transpose)")

PIXEL_SETS = ("antinous_holdout", "synthetic_val", "cotton (every 5th pixel; reported only)")
"""The pixel sets of :func:`pixel_sets`, in its order."""


def pixel_sets(data_dir: Path, out: Path, n_pixels: int, seed: int) -> dict:
    """``{name: (stacks, labels (N,), ys (N,), xs (N,))}``: the validation
    pixels of ``synthetic_val`` and ``antinous_holdout`` (as training draws
    them with ``--seed``) and cotton's every-5th pixel sample."""
    import numpy as np

    from epi_orm_keras import cache, data_folder, epi, hci, sources
    from epi_orm_keras.config import PatchConfig
    from epi_orm_keras.validation import validation_pixels

    settings = cache.CacheSettings(data_dir=str(data_dir), refocus=0, synthetic=0,
                                   holdout_scenes=("antinous",))
    path = cache.ensure_cache(out / f"cache_{sources.fingerprint(settings)[:12]}.h5", settings)
    loaded = cache.load_cache(path, PatchConfig().input_y_order)
    sets = {}
    for scene, ys, xs in validation_pixels(loaded.val, n_pixels, hci.EVAL_BORDER, seed):
        (level,) = scene.levels
        sets[scene.name] = (level.stacks, level.label[ys, xs], ys, xs)
    lf = data_folder.load_scene("cotton", data_dir)
    border = hci.EVAL_BORDER
    grid = np.arange(border, lf.shape[0] - border, 5)
    ys, xs = (a.ravel() for a in np.meshgrid(grid, grid, indexing="ij"))
    stacks = epi.stacks_from_light_field(lf, PatchConfig())
    sets["cotton (every 5th pixel; reported only)"] = (stacks, lf.gt_disp[ys, xs], ys, xs)
    return sets


def in_model_order(model, stacks):
    """``stacks`` viewed in ``model``'s ``input_y`` order (the sets are cut for any model)."""
    from epi_orm_keras.model import config_from_model

    return dataclasses.replace(stacks, input_y_order=config_from_model(model).input_y_order)




def score(model, sets: dict, batch_size: int) -> dict:
    """Per pixel set: metrics of every symmetry alone and of the combinations."""
    import numpy as np

    from epi_orm_keras import epi, metrics, symmetry
    from epi_orm_keras.inference import predict_patches

    result = {}
    for name, (stacks, labels, ys, xs) in sets.items():
        px, py = epi.cut_patch_pairs(in_model_order(model, stacks), ys, xs)
        preds = {symmetry.symmetry_name(s): predict_patches(model, px, py, batch_size, (s,))[0]
                 for s in symmetry.SYMMETRIES}
        stack = np.stack(list(preds.values()))
        no_transpose = np.stack([preds[symmetry.symmetry_name(s)] for s in symmetry.SYMMETRIES
                                 if not s[2]])
        combined = {"identity": preds["identity"], "mean of 8": stack.mean(axis=0),
                    "median of 8": np.median(stack, axis=0),
                    "mean of 4 (no transpose)": no_transpose.mean(axis=0)}
        entry = {key: metrics.summarise_errors(value - labels) for key, value in combined.items()}
        entry["single"] = {key: metrics.summarise_errors(value - labels)
                           for key, value in preds.items()}
        entry["spread"] = float(np.mean(stack.std(axis=0)))
        result[name] = entry
    return result


def table(results: dict) -> str:
    lines = ["| weights | pixels | prediction | BadPix 0.07 | 0.03 | 0.01 | MSE*100 |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for label, by_set in results.items():
        for name, entry in by_set.items():
            for key in COMBINATIONS:
                m = entry[key]
                lines.append(f"| {label} | {name} | {key} | {m['badpix_0.07']:.2f} | "
                             f"{m['badpix_0.03']:.2f} | {m['badpix_0.01']:.2f} | "
                             f"{m['mse_x100']:.3f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", type=Path, nargs="+", required=True)
    parser.add_argument("--data-dir", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=Path("runs/tta"))
    parser.add_argument("--pixels", type=int, default=8192,
                        help="validation pixels per scene (training's --val-pixels; 0: all)")
    parser.add_argument("--seed", type=int, default=0, help="training's --seed (picks the pixels)")
    parser.add_argument("--only", nargs="+", default=None,
                        help="score only these pixel sets (e.g. antinous_holdout)")
    parser.add_argument("--batch-size", type=int, default=VAL_BATCH)
    args = parser.parse_args(argv)

    if args.batch_size < 1 or args.pixels < 0:
        parser.error("--batch-size must be >= 1 and --pixels >= 0")
    if args.only and set(args.only) - set(PIXEL_SETS):
        parser.error(f"--only {sorted(set(args.only) - set(PIXEL_SETS))}: not among the pixel "
                     f"sets {list(PIXEL_SETS)}")
    from epi_orm_keras import backends, data_folder, formats, weights

    try:
        data_dir = data_folder.resolve_data_dir(args.data_dir)
        formats.check_output_dir(args.out, "--out")
    except (formats.LightFieldError, OSError) as exc:
        parser.error(str(exc))
    if data_dir is None:
        parser.error("no dataset: pass --data-dir or set $EPI_ORM_DATA")
    backends.select_backend(None)
    from epi_orm_keras.inference import inference_model

    try:
        models = [weights.load_model_file(path) for path in args.weights]
    except weights.WeightsError as exc:
        parser.error(str(exc))
    sets = pixel_sets(data_dir, args.out, args.pixels, args.seed)
    if args.only:
        sets = {name: value for name, value in sets.items() if name in args.only}
    report = args.out / "tta.json"
    results = json.loads(report.read_text()) if report.is_file() else {}
    for path, model in zip(args.weights, models):
        start = time.perf_counter()
        results[str(path)] = score(inference_model(model), sets, args.batch_size)
        formats.write_atomic(report, json.dumps(results, indent=2).encode())
        print(f"{path}: {time.perf_counter() - start:.0f} s", flush=True)
    print(table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
