"""Predict full-resolution disparity maps and score them with the HCI metrics.

Examples:
    python evaluate.py --scene cotton
    python evaluate.py --scene all --out outputs/eval
    python evaluate.py --lf-dir ../shared/lytro/2067
    python evaluate.py --weights model.hdf5 --scene cotton   # the authors' Keras-2 file
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "epi_orm_hci.weights.h5"


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", nargs="+", help="scene names under --data-dir, or 'all'")
    parser.add_argument("--lf-dir", nargs="+", type=Path, default=[],
                        help="light-field folders (HCI layout or NNNN_RR_CC.png captures)")
    parser.add_argument("--data-dir", type=Path, help="HCI dataset root (default $EPI_ORM_DATA, "
                        "./hci_dataset or ../shared/hci_dataset)")
    parser.add_argument("--weights", type=Path, default=None,
                        help=f".keras, .weights.h5 or the original Keras-2 .hdf5 (default "
                             f"{DEFAULT_WEIGHTS.relative_to(DEFAULT_WEIGHTS.parents[1])})")
    parser.add_argument("--out", type=Path, default=Path("outputs/eval"), help="output folder")
    # Same value as evaluation.DEFAULT_BATCH, written out because keras may only be imported
    # after --backend is read.
    parser.add_argument("--batch-size", type=int, default=512,
                        help="model batch (512 keeps a 512x512 scene under 2 GB peak RSS)")
    parser.add_argument("--mixed-precision", choices=("fp32", "bf16"), default="fp32")
    parser.add_argument("--backend", choices=("tensorflow", "jax", "torch"), default=None)
    parser.add_argument("--keep-batch-norm", action="store_true",
                        help="predict with the BN layers as trained instead of folded into the "
                             "convolutions (same numbers to float rounding, slower)")
    parser.add_argument("--synthetic-seed", type=int, default=0,
                        help="seed of the synthetic scene used when no dataset is found")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser.parse_args(argv)


def _light_fields(args):
    """Yield LightFields lazily (one in memory at a time)."""
    from epi_orm_keras import io, synthetic

    data_dir = args.data_dir or io.default_data_dir()
    scenes = args.scene
    if scenes is None and not args.lf_dir:
        if data_dir is None or not Path(data_dir).is_dir():
            print("no dataset found (set --data-dir or $EPI_ORM_DATA): evaluating a generated "
                  f"synthetic scene (seed {args.synthetic_seed}) with exact GT")
            yield synthetic.generate_light_field(args.synthetic_seed)
            return
        scenes = ["cotton"]
    if scenes:
        if data_dir is None:
            raise io.LightFieldError("no dataset folder: pass --data-dir or set $EPI_ORM_DATA")
        names = sorted(io.list_scenes(data_dir)) if scenes == ["all"] else scenes
        paths = [io.find_scene(name, data_dir) for name in names]  # fail before any work
        for path in paths:
            yield io.read_light_field(path)
    for path in args.lf_dir:
        yield io.read_light_field(path)


def main(argv=None) -> int:
    args = parse_args(argv)
    from epi_orm_keras import runtime

    runtime.select_backend(args.backend)
    from epi_orm_keras import evaluation, io, weights

    runtime.set_precision(args.mixed_precision)
    path = args.weights or DEFAULT_WEIGHTS
    if not path.is_file():
        if args.weights is None:
            print(f"error: no bundled weights at {DEFAULT_WEIGHTS}. Train them with "
                  "`python train.py` and pass --weights runs/<run>/best.weights.h5, or pass the "
                  "authors' Keras-2 file with --weights model.hdf5.", file=sys.stderr)
        else:
            print(f"error: {path}: weights file not found", file=sys.stderr)
        return 2
    try:
        model, _, report = weights.load_model_file(path)
        model = evaluation.inference_model(model, fold=not args.keep_batch_norm)
    except weights.WeightsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if report is not None:
        print(report.summary())
    results = []
    try:
        for lf in _light_fields(args):
            print(f"{lf.name}: {lf.shape[0]}x{lf.shape[1]}, {len(lf.views)} views")
            result = evaluation.evaluate_light_field(model, lf, args.out, args.batch_size,
                                                     progress=not args.no_progress)
            results.append(result)
    except io.LightFieldError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    evaluation.write_metrics(results, args.out / "metrics.json")
    print(evaluation.format_table(results))
    print(f"outputs in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
