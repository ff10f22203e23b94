"""EPI-ORM (Li et al., BMVC 2020) in Keras 3."""

__version__ = "0.1.0"
