"""The uniform average of fine-tuned models' weights (``weights.average_models``),
written as a ``.keras`` file beside a record of its ingredients.

    python benchmarks/soup.py --out runs/soup/soup.keras \\
        runs/r1_pseudo_ema_frozen/best.keras runs/r3_share/best.keras ...

``<out>`` (float32, plain BN, no optimizer) and ``<out>.json`` (each
ingredient's path and SHA-256) are written atomically; an existing ``<out>``
is refused unless ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("KERAS_BACKEND", "tensorflow")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("weights", type=Path, nargs="+", help="two or more model files")
    parser.add_argument("--out", type=Path, required=True, help="the averaged .keras file")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    if args.out.suffix != ".keras":
        parser.error(f"--out {args.out}: must end in .keras")
    if args.out.exists() and not args.overwrite:
        parser.error(f"--out {args.out}: exists (pass --overwrite to replace it)")
    missing = [str(p) for p in args.weights if not p.is_file()]
    if missing:
        parser.error(f"no such model file: {', '.join(missing)}")

    from epi_orm_keras.formats import write_atomic
    from epi_orm_keras.pseudo_gt import file_sha256
    from epi_orm_keras.run_folder import save_model_atomic
    from epi_orm_keras.weights import average_models

    model, _ = average_models(args.weights)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_model_atomic(model, args.out)
    record = {"ingredients": [{"path": str(p), "sha256": file_sha256(p)} for p in args.weights],
              "sha256": file_sha256(args.out)}
    write_atomic(args.out.with_name(args.out.name + ".json"), json.dumps(record, indent=2).encode())
    print(f"{args.out}: the mean of {len(args.weights)} models")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
