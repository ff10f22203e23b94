"""The pseudo-label threshold curve: coverage against the accuracy of the
labels it keeps, on scenes with GT that are not test scenes.

For each pixel set the teacher predicts the 8 symmetric copies of every pixel
(:func:`inference.symmetric_predictions`); a threshold t keeps the pixels
whose spread (max - min) is at most t, labelled with the median. Reported per
t: coverage, BadPix 0.07 / MSE*100 of the kept labels, and of the single
prediction on the same pixels. Pixel sets: ``synthetic_val`` (a scene no
weights train on) and ``antinous_holdout`` (antinous' bottom 128 rows),
drawn as training draws its validation pixels (benchmarks/tta.py).

    python -m experiments.self_training.pseudo_threshold --weights weights/epi_orm_hci.keras \
        --out experiments/self_training/results/pseudo_threshold.json

The rule that picks ``pseudo_labels --threshold`` is in NOTES.md; cotton
is not scored here.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from experiments import checks

os.environ.setdefault("KERAS_BACKEND", "tensorflow")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

THRESHOLDS = (0.02, 0.04, 0.06, 0.08, 0.10, 0.12, 0.15, 0.20, 0.30, 0.50)
SETS = ("synthetic_val", "antinous_holdout")


def curve(preds, labels, thresholds=THRESHOLDS) -> list:
    """Rows of the curve for (8, N) predictions and (N,) labels."""
    import numpy as np

    from epi_orm_keras import metrics

    median = np.median(preds, axis=0)
    spread = preds.max(axis=0) - preds.min(axis=0)
    rows = []
    for t in thresholds:
        keep = spread <= t
        row = {"threshold": t, "coverage": float(keep.mean()), "pixels": int(keep.sum())}
        if keep.any():
            pseudo = metrics.summarise_errors(median[keep] - labels[keep])
            single = metrics.summarise_errors(preds[0][keep] - labels[keep])
            row.update({"pseudo_badpix_0.07": pseudo["badpix_0.07"],
                        "pseudo_mse_x100": pseudo["mse_x100"],
                        "single_badpix_0.07": single["badpix_0.07"],
                        "single_mse_x100": single["mse_x100"]})
        rows.append(row)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.self_training.pseudo_threshold",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)

    parser.add_argument("--weights", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True,
                        help="JSON record (e.g. experiments/self_training/results/"
                             "pseudo_threshold.json)")
    parser.add_argument("--pixels", type=checks.bounded(int, 0, 10_000_000), default=16384, help="pixels per set (0: all)")
    checks.add_pixel_set_arguments(parser)
    args = parser.parse_args(argv)

    return checks.run(lambda: _curves(args))


def _curves(args) -> int:

    checks.positive(args.batch_size, "--batch-size")
    if args.pixels < 0:
        raise checks.ScriptError(f"--pixels must be >= 0, got {args.pixels}")
    checks.output_file(args.out)
    data_dir = checks.data_folder(args.data_dir)
    from epi_orm_keras import runtime

    runtime.select_backend(None)
    args.precision = checks.resolve_precision(args.precision)
    model, = checks.loaded_models([args.weights])
    from experiments.pixel_sets import pixel_sets, symmetric_set_predictions

    from epi_orm_keras import formats
    from epi_orm_keras.inference import inference_model
    from experiments.self_training.pseudo_gt import file_sha256

    model = inference_model(model, dtype=runtime.dtype_policy_name(args.precision))
    with checks.scratch_folder(args.cache_dir) as scratch:
        sets = pixel_sets(data_dir, scratch, args.pixels, 0)
    result = {"weights": str(args.weights), "sha256": file_sha256(args.weights),
              "precision": args.precision, "sets": {}}
    for name in SETS:
        preds, labels = symmetric_set_predictions(model, sets[name],
                                                  args.batch_size)
        result["sets"][name] = curve(preds, labels)
        print(f"| {name} | threshold | coverage | pseudo BadPix 0.07 / MSE*100 | "
              "single on the same pixels |")
        for row in result["sets"][name]:
            print(f"| | {row['threshold']:.2f} | {100 * row['coverage']:.1f}% | "
                  f"{row.get('pseudo_badpix_0.07', float('nan')):.2f} / "
                  f"{row.get('pseudo_mse_x100', float('nan')):.3f} | "
                  f"{row.get('single_badpix_0.07', float('nan')):.2f} / "
                  f"{row.get('single_mse_x100', float('nan')):.3f} |", flush=True)
    formats.write_atomic(args.out, json.dumps(result, indent=2).encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
