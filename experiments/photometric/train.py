"""train.py with the self-supervised photometric loss on scenes without GT
(every flag of train.py, and --photometric-weight; see NOTES.md). The no-GT
scenes are given as scene folders, e.g.

    python -m experiments.photometric.train --run-dir runs/selfsup --synthetic 8 \\
        --extra-scenes $EPI_ORM_DATA/additional/{greek,kitchen,rosemary,vinyl}

A run made here resumes only from here, with the same weight (config.json
names the study and holds the weight as its study_settings).
"""

from __future__ import annotations

import sys
from pathlib import Path

STUDY = "photometric"
SETTING = "photometric_weight"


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
    """The study's hooks; the weight defaults to the run's own on --resume
    (read, never written here: the core writes it to config.json once it
    holds the run folder, and refuses a resume with another weight)."""
    from epi_orm_keras.run_folder import run_study_settings
    from epi_orm_keras.training import TrainingHooks, TrainConfigError

    from .loss import PhotometricWhereUnlabelled

    run_dir = Path(getattr(args, "run_dir", "runs/epi_orm"))
    saved = run_study_settings(run_dir).get(SETTING) if args.resume else None
    weight = args.photometric_weight
    weight = (saved if saved is not None else 1.0) if weight is None else weight
    if not weight >= 0:
        raise TrainConfigError(f"--photometric-weight must be >= 0, got {weight}")
    return TrainingHooks(name=STUDY, input_loss=PhotometricWhereUnlabelled(weight),
                         settings={SETTING: weight})


def main(argv=None) -> int:
    from epi_orm_keras.commands import train

    return train.main(argv, hooks=hooks, parser=build_parser())


if __name__ == "__main__":
    sys.exit(main())
