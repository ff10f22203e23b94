"""The command-line programs: ``epi-orm-evaluate`` and ``epi-orm-train``
(also ``python evaluate.py`` / ``python train.py`` in a clone)."""
