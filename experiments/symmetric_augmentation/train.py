"""train.py with the symmetric augmentation (every flag of train.py; see
NOTES.md). A run made here resumes only from here (config.json names the
study).

    python -m experiments.symmetric_augmentation.train --run-dir runs/sym --synthetic 8
"""

from __future__ import annotations

import sys

STUDY = "symmetric_augmentation"


def hooks(args):
    from epi_orm_keras.training import TrainingHooks

    from .transform import symmetric_copies

    return TrainingHooks(name=STUDY, transform=symmetric_copies)


def main(argv=None) -> int:
    from epi_orm_keras.commands import train

    parser = train.build_parser(prog="python -m experiments.symmetric_augmentation.train",
                                description=__doc__)
    return train.main(argv, hooks=hooks, parser=parser)


if __name__ == "__main__":
    sys.exit(main())
