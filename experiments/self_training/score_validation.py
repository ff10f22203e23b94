"""Score weights files on the validation pixels of the self-training rule
(RESULTS.md, "Self-training"): 8,192 pixels each of ``synthetic_val`` and
``antinous_holdout`` as training's ``--seed 0`` draws them, single prediction
and median of the 8 symmetries (``--tta``), with each BadPix figure's binomial
spread; cotton's every-5th-pixel sample is scored and reported only.

    python -m experiments.self_training.score_validation --weights weights/epi_orm_hci.keras \
        runs/r1_plain/best.keras --out experiments/self_training/results/scores.json

Results are merged into ``--out`` per weights file (an interrupted scoring
keeps the files it finished) and printed as a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("KERAS_BACKEND", "tensorflow")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

SETS = ("synthetic_val", "antinous_holdout")
COTTON = "cotton (every 5th pixel; reported only)"
RENDERED = "rendered_val"
RENDERED_PIXELS = 1024
"""Pixels of each rendered validation scene (8 scenes: 8,192, as each other set)."""


def binomial_spread(percent: float, n: int) -> float:
    """Standard deviation (points) of a BadPix percentage measured on n pixels."""
    p = percent / 100
    return 100 * math.sqrt(max(p * (1 - p), 0.0) / max(n, 1))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.self_training.score_validation",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    from experiments import checks

    parser.add_argument("--weights", type=Path, nargs="+", required=True)
    parser.add_argument("--labels", nargs="+", default=None, help="row labels (default: paths)")
    parser.add_argument("--out", type=Path, required=True,
                        help="JSON record, merged into when it exists (e.g. "
                             "experiments/self_training/results/scores.json)")
    parser.add_argument("--no-cotton", action="store_true", help="skip the reported cotton sample")
    checks.add_pixel_set_arguments(parser)
    parser.add_argument("--render-dirs", type=Path, nargs="*", default=(),
                        help="folders of rendered scenes (experiments/rendered_scenes): 1,024 "
                             "pixels of each, pooled as the set 'rendered_val'")
    parser.add_argument("--only-rendered", action="store_true",
                        help="score the rendered set only")
    args = parser.parse_args(argv)
    labels = args.labels or [str(p) for p in args.weights]
    if len(labels) != len(args.weights):
        parser.error("--labels needs one label per --weights file")
    return checks.run(lambda: _score(args, labels))


def _score(args, labels) -> int:
    from experiments import checks

    checks.positive(args.batch_size, "--batch-size")
    checks.output_file(args.out)
    checks.folders(args.render_dirs, "--render-dirs")
    data_dir = None if args.only_rendered else checks.data_folder(args.data_dir)
    from epi_orm_keras import runtime

    runtime.select_backend(None)
    args.precision = checks.resolve_precision(args.precision)
    loaded = checks.loaded_models(args.weights)
    results = json.loads(args.out.read_text()) if args.out.is_file() else {}

    import numpy as np
    from experiments.pixel_sets import pixel_sets, rendered_sets, symmetric_set_predictions

    from epi_orm_keras import formats, metrics
    from epi_orm_keras.inference import inference_model
    from experiments.self_training.pseudo_gt import file_sha256

    policy = runtime.dtype_policy_name(args.precision)
    rendered = {}
    for folder in args.render_dirs:
        rendered.update(rendered_sets(folder, RENDERED_PIXELS))
    with checks.scratch_folder(args.cache_dir) as scratch:
        sets = {} if args.only_rendered else pixel_sets(data_dir, scratch, 8192, 0)
    names = [] if args.only_rendered else list(SETS) + ([] if args.no_cotton else [COTTON])
    if rendered:
        names.append(RENDERED)
    for label, path, model in zip(labels, args.weights, loaded):
        model = inference_model(model, dtype=policy)
        entry = {"path": str(path), "sha256": file_sha256(path), "precision": args.precision}
        for name in names:
            if name == RENDERED:           # the rendered scenes' pixels, pooled
                parts = [symmetric_set_predictions(model, one,
                                                   args.batch_size) for one in rendered.values()]
                preds = np.concatenate([p for p, _ in parts], axis=1)
                truth = np.concatenate([t for _, t in parts])
            else:
                preds, truth = symmetric_set_predictions(model, sets[name],
                                                         args.batch_size)
            for kind, pred in (("single", preds[0]), ("tta", np.median(preds, axis=0))):
                figures = metrics.summarise_errors(pred - truth)
                figures["badpix_0.07_spread"] = binomial_spread(figures["badpix_0.07"], truth.size)
                figures["pixels"] = int(truth.size)
                entry[f"{name}/{kind}"] = figures
        results[label] = {**results.get(label, {}), **entry}
        formats.write_atomic(args.out, json.dumps(results, indent=2).encode())
    print("| weights | " + " | ".join(f"{n} single | {n} --tta" for n in names) + " |")
    for label, entry in results.items():
        cells = []
        for name in names:
            for kind in ("single", "tta"):
                m = entry.get(f"{name}/{kind}")
                cells.append("-" if m is None else f"{m['badpix_0.07']:.2f} ± "
                             f"{m['badpix_0.07_spread']:.2f} / {m['mse_x100']:.3f}")
        print(f"| {label} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
