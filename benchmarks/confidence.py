"""How well the --tta confidence ranks pixels on a scene with GT: the
sparsification curve of the median of 8 and of the single prediction, both
ranked by the confidence of the 8 copies, and their AUSE.

    python -m benchmarks.confidence --scene cotton --stride 5 --out results/confidence_cotton.json

Predicts every ``stride``-th row and column of the scored region (stride 1:
the full map, 8x a single evaluation's time) and writes the figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

from epi_orm_keras.cli import error_exit

FRACTIONS = (0.25, 0.5, 0.75, 0.8, 0.9, 1.0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="cotton", help="a scene with GT (default: cotton)")
    parser.add_argument("--weights", default="epi_orm_hci", help="preset or model file")
    parser.add_argument("--data-dir", default=None, help="HCI root (default $EPI_ORM_DATA)")
    parser.add_argument("--stride", type=int, default=5, help="pixel grid step (default: 5)")
    parser.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "auto"))
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    args = parser.parse_args(argv)
    if args.stride < 1:
        parser.error(f"--stride must be >= 1, got {args.stride}")
    from epi_orm_keras import data_folder, lightfield

    try:
        data_dir = data_folder.require_data_dir(args.data_dir)
        scene = data_folder.find_scene(args.scene, data_dir)
    except lightfield.LightFieldError as exc:
        return error_exit(exc)
    import numpy as np

    from epi_orm_keras import backends, plan

    backends.select_backend(None)
    from epi_orm_keras import epi, formats, hci, inference, metrics, symmetry, weights

    lf = lightfield.read_light_field(scene)
    if lf.gt_disp is None:
        return error_exit(f"{scene}: no GT to rank against")
    precision, reason = plan.resolve_precision(args.precision)
    trained = weights.load_model_file(args.weights)
    model = inference.inference_model(trained, dtype=plan.dtype_policy_name(precision))
    height, width = lf.shape
    grid_y = np.arange(hci.EVAL_BORDER, height - hci.EVAL_BORDER, args.stride)
    grid_x = np.arange(hci.EVAL_BORDER, width - hci.EVAL_BORDER, args.stride)
    ys, xs = (a.ravel() for a in np.meshgrid(grid_y, grid_x, indexing="ij"))
    print(f"{lf.name}: {len(ys):,} pixels x {len(symmetry.SYMMETRIES)} copies, {precision}")
    start = time.perf_counter()
    px, py = epi.cut_patch_pairs(epi.stacks_from_light_field(lf, trained.model_config.patch),
                                 ys, xs)
    copies = inference.predict_patches(model, px, py, 512, symmetry.SYMMETRIES)
    seconds = time.perf_counter() - start
    gt = lf.gt_disp[ys, xs][None]
    confidence = inference.confidence(copies.max(axis=0) - copies.min(axis=0))[None]
    record = {"scene": lf.name, "weights": args.weights, "pixels": int(len(ys)),
              "stride": args.stride, "precision": precision, "precision_reason": reason,
              "seconds": round(seconds, 1), "machine": platform.processor() or platform.machine(),
              "date": time.strftime("%Y-%m-%d"), "fractions": list(FRACTIONS),
              "confidence": "0.07 / (0.07 + spread) of the 8 symmetric copies"}
    for name, disp in (("median_of_8", np.median(copies, axis=0)), ("single", copies[0])):
        curve = metrics.sparsification(disp[None], gt, confidence, border=0)
        order = np.argsort(-confidence.ravel(), kind="stable")
        err = np.abs(disp - gt[0])[order]
        record[name] = {
            "badpix_0.07": [float(100 * np.mean(err[:max(1, int(np.ceil(f * err.size)))] > 0.07))
                            for f in FRACTIONS],
            "mse_x100": [float(100 * np.mean(err[:max(1, int(np.ceil(f * err.size)))] ** 2))
                         for f in FRACTIONS],
            "ause_badpix_0.07": curve["ause_badpix_0.07"], "ause_mse_x100": curve["ause_mse_x100"]}
    formats.write_atomic(args.out, (json.dumps(record, indent=2) + "\n").encode())
    for name in ("median_of_8", "single"):
        r = record[name]
        print(f"{name}: BadPix 0.07 of the most confident "
              + ", ".join(f"{round(100 * f)}% {v:.2f}" for f, v in zip(FRACTIONS, r["badpix_0.07"]))
              + f"; AUSE {r['ause_badpix_0.07']:.2f}")
    print(f"{seconds:.0f} s; written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
