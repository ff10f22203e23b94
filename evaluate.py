"""``python evaluate.py``: the same program as ``epi-orm-evaluate``
(:mod:`epi_orm_keras.commands.evaluate`)."""

import sys

from epi_orm_keras.commands.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
