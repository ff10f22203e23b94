"""``python train.py``: the same program as ``epi-orm-train``
(:mod:`epi_orm_keras.commands.train`)."""

import sys

from epi_orm_keras.commands.train import main

if __name__ == "__main__":
    sys.exit(main())
