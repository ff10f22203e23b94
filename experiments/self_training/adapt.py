"""evaluate.py with test-time adaptation: before each scene is predicted, a
copy of the weights is fine-tuned on the scene's own confident pseudo labels
(:mod:`.adaptation`; not the paper's method). Every flag of evaluate.py, and:

    python -m experiments.self_training.adapt --adapt 300 --lf-dir ../shared/lytro/2067

Rows are labelled ``<weights> +adapt <steps really run>`` and kept apart from
the paper comparison; the adaptation time is part of the scene's runtime.
"""

from __future__ import annotations

import argparse
import sys

from experiments.checks import bounded

from .config import MAX_STEPS, AdaptSettings


def split_args(argv=None):
    """(adaptation flags, evaluate.py's flags)."""
    parser = argparse.ArgumentParser(prog="python -m experiments.self_training.adapt",
                                     description=__doc__, add_help=False,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--adapt", type=bounded(int, 1, MAX_STEPS), default=300,
                        help=f"fine-tuning steps per scene, 1..{MAX_STEPS} (default: 300)")
    parser.add_argument("--adapt-threshold", type=bounded(float, 1e-6, 10.0),
                        default=AdaptSettings.threshold,
                        help="pseudo-label spread threshold in px (default: "
                             f"{AdaptSettings.threshold})")
    parser.add_argument("--adapt-stride", type=bounded(int, 1, 512), default=AdaptSettings.stride,
                        help=f"label every ADAPT_STRIDE-th pixel (default: {AdaptSettings.stride})")
    args, rest = parser.parse_known_args(argv)
    if "-h" in rest or "--help" in rest:
        parser.print_help()
        print("\nevaluate.py's flags:")
        return None, rest
    if not 1 <= args.adapt <= MAX_STEPS:
        parser.error(f"--adapt must be in 1..{MAX_STEPS}, got {args.adapt}")
    if not args.adapt_threshold > 0:
        parser.error(f"--adapt-threshold must be > 0, got {args.adapt_threshold}")
    if args.adapt_stride < 1:
        parser.error(f"--adapt-stride must be >= 1, got {args.adapt_stride}")
    return AdaptSettings(steps=args.adapt, threshold=args.adapt_threshold,
                         stride=args.adapt_stride), rest


def main(argv=None) -> int:
    from epi_orm_keras.commands import evaluate

    settings, rest = split_args(argv)
    if settings is None:
        return evaluate.main(rest)

    def scene_model(trained, lf, batch_size, policy):
        from .adaptation import adapt

        return adapt(trained, lf, settings, batch_size, dtype=policy,
                     progress=sys.stdout.isatty())

    print(f"--adapt {settings.steps}: each scene's own confident pseudo labels fine-tune a copy "
          "of the weights first (not the paper's method; its time is in the runtime)")
    return evaluate.main(rest, scene_model=scene_model)


if __name__ == "__main__":
    sys.exit(main())
