"""Score weights on the held-out bands of a five-scene cache (the rule in
README.md beside this file): BadPix 0.07 and MSE*100 per band, antinous'
(truth) apart from the teacher bands (agreement with EPINET).

    python -m benchmarks.five_scenes.score_bands --cache runs/five/cache.h5 \\
        --weights epi_orm_hci runs/five/best.keras --pixels 0 --out runs/bands.json

``--pixels 8192 --seed 0`` scores the pixels training's validation draws;
``--pixels 0`` every pixel of every band (the replacement rule).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

TRUTH = "antinous_holdout"
"""The band with real GT; every other ``*_holdout`` band is a teacher's."""


def score(weights: list, cache_path, pixels: int, seed: int, batch_size: int = 512) -> dict:
    """``{weights: {band: {"badpix_0.07", "mse_x100", "pixels"}, "teacher_mean_badpix_0.07"}}``."""
    import epi_orm_keras
    from epi_orm_keras import cache, hci, inference, metrics, plan
    from epi_orm_keras.validation import source_errors, validation_pixels

    results = {}
    for name in weights:
        model = epi_orm_keras.load(name)
        data = cache.load_cache(cache_path, model.model_config.input_y_order)
        bands = [s for s in data.val if s.name.endswith("_holdout")]
        picks = validation_pixels(bands, pixels, hci.EVAL_BORDER, seed)
        fast = inference.inference_model(model, dtype=plan.dtype_policy_name("fp32"))
        errors = source_errors(fast, picks, batch_size)
        row = {band: {k: v for k, v in metrics.summarise_errors(e).items()
                      if k in ("badpix_0.07", "mse_x100", "pixels")}
               for band, e in errors.items()}
        teachers = [v["badpix_0.07"] for band, v in row.items() if band != TRUTH]
        row["teacher_mean_badpix_0.07"] = sum(teachers) / len(teachers) if teachers else None
        results[str(name)] = row
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, required=True)
    parser.add_argument("--weights", nargs="+", required=True)
    parser.add_argument("--pixels", type=int, default=0, help="per band (0: all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    from epi_orm_keras import cache, formats, weights
    from epi_orm_keras.cli import error_exit

    start = time.perf_counter()
    try:
        results = score(args.weights, args.cache, args.pixels, args.seed)
    except (cache.CacheError, weights.WeightsError, formats.LightFieldError) as exc:
        return error_exit(exc)
    record = {"machine": platform.processor() or platform.machine(),
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
              "cache": str(args.cache), "pixels_per_band": args.pixels or "all",
              "seconds": round(time.perf_counter() - start, 1), "scores": results}
    text = json.dumps(record, indent=2)
    if args.out:
        formats.write_atomic(args.out, text.encode())
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
