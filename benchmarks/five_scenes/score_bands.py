"""Score weights on the held-out bands of a five-scene cache (the rule in
README.md beside this file): BadPix 0.07 and MSE*100 per band, antinous'
(truth) apart from the teacher bands (agreement with EPINET).

    python -m benchmarks.five_scenes.score_bands --cache runs/five/cache.h5 \\
        --weights epi_orm_hci runs/five/best.keras --pixels 0 --out runs/bands.json

``--pixels 8192 --seed 0`` scores the pixels training's validation draws;
``--pixels 0`` every pixel of every band (the replacement rule).
``--log runs/five/log.csv`` applies the replacement rule (:func:`verdict`) to
every weights file after the first, the first being the bundled preset.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

from epi_orm_keras.config import MONITOR_METRIC, val_key
from epi_orm_keras.sources import HOLDOUT_SUFFIX, holdout_name

TRUTH_SCENE = "antinous"
"""The one training scene with real GT."""

TRUTH = holdout_name(TRUTH_SCENE)
"""The band with real GT; every other held-out band is a teacher's."""

MONITOR = val_key(MONITOR_METRIC, TRUTH)
"""The long run's monitored score, the log.csv column of the rule's spread."""

TRAINING_ROWS = f"{TRUTH_SCENE}_training_rows"
"""The truth scene's rows above its band, as training sees them (refocused)."""


def band_picks(val_sources: list, pixels: int, seed: int, extra: list = ()) -> list:
    """The held-out bands' pixels as training's validation draws them (every
    source of ``val_sources`` drawn in order, those not a band then dropped),
    and ``extra`` sources drawn after them; :func:`validation_pixels`' entries."""
    from epi_orm_keras import hci
    from epi_orm_keras.validation import validation_pixels

    picks = validation_pixels([*val_sources, *extra], pixels, hci.EVAL_BORDER, seed)
    kept = {id(source) for source in extra}
    return [pick for pick in picks if pick[0].name.endswith(HOLDOUT_SUFFIX) or id(pick[0]) in kept]


def score(weights: list, cache_path, pixels: int, seed: int, batch_size: int = 512,
          training_rows: bool = False) -> dict:
    """``{weights: {band: {"badpix_0.07", "mse_x100", "pixels"}, "teacher_mean_badpix_0.07"}}``.

    ``training_rows`` adds :data:`TRAINING_ROWS`, the truth scene's training
    rows at its refocus level nearest 0 px: a band worse than the rows the
    weights trained on is the fit not carrying over within the scene."""
    import dataclasses

    import epi_orm_keras
    from epi_orm_keras import cache, inference, metrics, plan
    from epi_orm_keras.validation import source_errors

    results = {}
    for name in weights:
        model = epi_orm_keras.load(name)
        data = cache.load_cache(cache_path, model.model_config.input_y_order)
        extra = []
        if training_rows:
            (scene,) = [s for s in data.train if s.name == TRUTH_SCENE]
            level = min(scene.levels, key=lambda lv: abs(lv.alpha))
            extra.append(dataclasses.replace(scene, name=TRAINING_ROWS, levels=[level]))
        picks = band_picks(data.val, pixels, seed, extra)
        fast = inference.inference_model(model, dtype=plan.dtype_policy_name("fp32"))
        errors = source_errors(fast, picks, batch_size)
        row = {band: {k: v for k, v in metrics.summarise_errors(e).items()
                      if k in ("badpix_0.07", "mse_x100", "pixels")}
               for band, e in errors.items()}
        teachers = [v["badpix_0.07"] for band, v in row.items()
                    if band not in (TRUTH, TRAINING_ROWS)]
        row["teacher_mean_badpix_0.07"] = sum(teachers) / len(teachers) if teachers else None
        results[str(name)] = row
    return results


def rule_spread(log_rows: list) -> float:
    """The spread (max - min) of the run's last three validations of :data:`MONITOR`.

    Args:
        log_rows: the run's log.csv as dicts, oldest first.

    Raises:
        ValueError: the log has fewer than three validations of :data:`MONITOR`.
    """
    last = [float(row[MONITOR]) for row in log_rows if row.get(MONITOR) not in (None, "")][-3:]
    if len(last) < 3:
        raise ValueError(f"the rule needs three validations of {MONITOR}; the log has {len(last)}")
    return max(last) - min(last)


def verdict(incumbent: dict, challenger: dict, spread: float) -> dict:
    """The replacement rule (README.md beside this file): ``challenger`` replaces
    ``incumbent`` when its truth-band BadPix 0.07 is lower by more than
    ``spread`` (:func:`rule_spread`) and its mean teacher-band BadPix 0.07 is
    not higher.

    Args:
        incumbent, challenger: rows of :func:`score` (the same bands and pixels).

    Returns:
        ``{"gain", "spread", "teacher_mean_change", "replaces"}``; gain is the
        incumbent's truth BadPix less the challenger's.
    """
    gain = incumbent[TRUTH]["badpix_0.07"] - challenger[TRUTH]["badpix_0.07"]
    before, after = (row["teacher_mean_badpix_0.07"] for row in (incumbent, challenger))
    change = None if before is None or after is None else after - before
    return {"gain": gain, "spread": spread, "teacher_mean_change": change,
            "replaces": gain > spread and (change is None or change <= 0)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, required=True)
    parser.add_argument("--weights", nargs="+", required=True)
    parser.add_argument("--pixels", type=int, default=0, help="per band (0: all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--training-rows", action="store_true",
                        help=f"also score {TRAINING_ROWS} (the rows the truth band is held "
                             "out of)")
    parser.add_argument("--log", type=Path,
                        help="the run's log.csv: apply the replacement rule to the weights "
                             "after the first")
    args = parser.parse_args(argv)
    from benchmarks.five_scenes.keep_checkpoint import cpu_description
    from epi_orm_keras import cache, formats, weights
    from epi_orm_keras.cli import error_exit

    spread = None
    if args.log:                             # checked before the scoring's minutes
        try:
            with args.log.open(newline="") as f:
                spread = rule_spread(list(csv.DictReader(f)))
        except OSError as exc:
            return error_exit(f"--log {args.log}: {exc.strerror or exc}")
        except ValueError as exc:
            return error_exit(f"--log {args.log}: {exc}")
    start = time.perf_counter()
    try:
        results = score(args.weights, args.cache, args.pixels, args.seed,
                        training_rows=args.training_rows)
        rows = list(results.values())
        verdicts = {name: verdict(rows[0], row, spread)
                    for name, row in list(results.items())[1:]} if spread is not None else None
    except (cache.CacheError, weights.WeightsError, formats.LightFieldError) as exc:
        return error_exit(exc)
    record = {"machine": cpu_description(),
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
              "cache": str(args.cache), "pixels_per_band": args.pixels or "all",
              "seconds": round(time.perf_counter() - start, 1), "scores": results}
    if verdicts is not None:
        record["verdicts"] = verdicts
    text = json.dumps(record, indent=2)
    if args.out:
        formats.write_atomic(args.out, text.encode())
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
