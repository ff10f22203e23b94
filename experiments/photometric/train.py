"""train.py with the self-supervised photometric loss on scenes without GT
(every flag of train.py, and --photometric-weight; see NOTES.md). The no-GT
scenes are given as scene folders, e.g.

    python -m experiments.photometric.train --run-dir runs/selfsup --synthetic 8 \\
        --extra-scenes $EPI_ORM_DATA/additional/{greek,kitchen,rosemary,vinyl}

A run made here resumes only from here, with the same weight (config.json
names the study; photometric.json holds the weight).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

STUDY = "photometric"
SETTINGS_FILE = "photometric.json"


def build_parser():
    from epi_orm_keras.commands import train

    parser = train.build_parser(prog="python -m experiments.photometric.train",
                                description=__doc__)
    group = parser.add_argument_group("photometric study")
    group.add_argument("--photometric-weight", type=float, default=None,
                       help="weight of the photometric loss beside the MAE (default: 1.0, "
                            "or the run's own with --resume)")
    return parser


def hooks(args):
    """The study's hooks; the weight is the run's own on --resume, checked."""
    from epi_orm_keras.training import TrainingHooks, TrainConfigError

    from .loss import PhotometricWhereUnlabelled

    run_dir = Path(getattr(args, "run_dir", "runs/epi_orm"))
    saved_file = run_dir / SETTINGS_FILE
    saved = json.loads(saved_file.read_text())["weight"] if saved_file.is_file() else None
    weight = args.photometric_weight
    if args.resume and saved is not None:
        if weight is not None and weight != saved:
            raise TrainConfigError(f"{run_dir}: the run was made with --photometric-weight "
                                   f"{saved:g}; it resumes with the same, not {weight:g}")
        weight = saved
    weight = 1.0 if weight is None else weight
    if not weight >= 0:
        raise TrainConfigError(f"--photometric-weight must be >= 0, got {weight}")
    from epi_orm_keras.formats import write_atomic

    write_atomic(saved_file, json.dumps({"weight": weight}).encode())
    return TrainingHooks(name=STUDY, input_loss=PhotometricWhereUnlabelled(weight))


def main(argv=None) -> int:
    from epi_orm_keras.commands import train

    return train.main(argv, hooks=hooks, parser=build_parser())


if __name__ == "__main__":
    sys.exit(main())
