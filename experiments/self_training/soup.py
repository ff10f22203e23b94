"""Model soups: the uniform average of fine-tuned models' weights
(:func:`average_models`), written as a ``.keras`` file beside a record of
its ingredients. Part of the self-training study (NOTES.md).

    python -m experiments.self_training.soup --out runs/soup/soup.keras \\
        runs/r1/best.keras runs/r2/best.keras ...

``<out>`` (float32, plain BN, no optimizer) and ``<out>.json`` (each
ingredient's path and SHA-256) are written atomically; an existing ``<out>``
is refused unless ``--overwrite``. Every input is loaded and checked before
anything is averaged or written.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def average_models(paths, dtype: str = "float32"):
    """The uniform average of several models' weights ("model soup"): a
    weight-space ensemble of fine-tunes from one start, one network's cost.

    Why: fine-tunes of the same weights with BN frozen share their BN
    statistics and stay in one basin, where the average of the weights is a
    network of its own (Wortsman et al., "Model soups", ICML 2022); it is the
    across-run counterpart of the optimizer's EMA. Not the paper's method.

    Args:
        paths: two or more model files (``weights.load_model_file``) of one
            architecture and ``input_y`` order.
        dtype: dtype policy of the returned model.

    Returns:
        (model, cfg): an :class:`~epi_orm_keras.model.EPIORM` with plain BN
        layers whose every variable is the mean of the files' (float64 mean,
        stored as float32), and its :class:`ModelConfig`.

    Raises:
        WeightsError: fewer than two files, or files of different
            architectures or view orders (named).
    """
    from epi_orm_keras.model import build_model, weighted_layer_names
    from epi_orm_keras.weights import WeightsError, load_model_file

    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise WeightsError(f"averaging needs two or more model files, got {len(paths)}")
    sums, cfg = None, None
    for path in paths:
        model = load_model_file(path)
        this_cfg = model.model_config
        if cfg is None:
            cfg = this_cfg
        elif this_cfg != cfg:
            first, this = cfg.to_dict(), this_cfg.to_dict()
            diff = {k: (first[k], this[k]) for k in first if first[k] != this[k]}
            raise WeightsError(f"{path}: another network than {paths[0]} ({diff}); only one "
                               "architecture and view order can be averaged")
        layer_weights = {name: model.get_layer(name).get_weights()
                         for name in weighted_layer_names(model)}
        if sums is None:
            sums = {name: [w.astype(np.float64) for w in ws] for name, ws in layer_weights.items()}
        else:
            for name, ws in layer_weights.items():
                sums[name] = [s + w for s, w in zip(sums[name], ws)]
    out = build_model(cfg, dtype=dtype)
    for name, ws in sums.items():
        out.get_layer(name).set_weights([(w / len(paths)).astype(np.float32) for w in ws])
    return out, cfg


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.self_training.soup",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("weights", type=Path, nargs="+", help="two or more model files")
    parser.add_argument("--out", type=Path, required=True, help="the averaged .keras file")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    args = parser.parse_args(argv)
    if len(args.weights) < 2:
        parser.error(f"averaging needs two or more model files, got {len(args.weights)}")
    if args.out.suffix != ".keras":
        parser.error(f"--out {args.out}: must end in .keras")
    if args.out.is_dir() or (args.out.exists() and not args.overwrite):
        parser.error(f"--out {args.out}: exists (pass --overwrite to replace a file)")
    missing = [str(p) for p in args.weights if not p.is_file()]
    if missing:
        parser.error(f"no such model file: {', '.join(missing)}")

    from experiments import checks

    return checks.run(lambda: _write_soup(args))


def _write_soup(args) -> int:
    from epi_orm_keras import formats, runtime
    from experiments import checks

    checks.output_file(args.out)
    runtime.select_backend(None)
    from epi_orm_keras.run_folder import save_model_atomic

    from .pseudo_gt import file_sha256

    model, _ = average_models(args.weights)
    save_model_atomic(model, args.out)
    record = {"ingredients": [{"path": str(p), "sha256": file_sha256(p)} for p in args.weights],
              "sha256": file_sha256(args.out)}
    formats.write_atomic(args.out.with_name(args.out.name + ".json"),
                         json.dumps(record, indent=2).encode())
    print(f"{args.out}: the mean of {len(args.weights)} models")
    return 0


if __name__ == "__main__":
    sys.exit(main())
