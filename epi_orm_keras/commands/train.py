"""Train EPI-ORM with the paper's recipe (RMSprop 1e-4, MAE, batch 128,
5,000 steps per epoch, EPIR x8) from the offline patch cache.

Examples (``python train.py`` in a clone is the same program):
    epi-orm-train --run-dir runs/hci                  # the paper's recipe
    epi-orm-train --run-dir runs/hci --resume         # continue an interrupted run
    epi-orm-train --run-dir runs/ft --init-weights epi_orm_hci --lr 1e-5 --steps 5000
    epi-orm-train --label-maps method_maps/epinet --holdout-scenes antinous greek

The flags are the fields of TrainConfig, CacheSettings and ModelConfig
(epi_orm_keras.config). With --resume the run's config.json is the starting
point and only the flags given change it.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from epi_orm_keras.cli import error_exit
from epi_orm_keras.errors import EpiOrmError, one_line

ESSENTIALS = ("run_dir", "total_steps", "init_weights", "data_dir", "label_maps", "backend",
              "resume", "overwrite")
"""The flags ``--help`` shows (``--help-all``: every one)."""


def build_parser(prog: str | None = None, description: str | None = None
                 ) -> argparse.ArgumentParser:
    from epi_orm_keras import cli
    from epi_orm_keras.config import CacheSettings, ModelConfig, TrainConfig

    parser = cli.parser_with_help(ESSENTIALS, prog=prog, description=description or __doc__,
                                  epilog="--help-all lists every flag.")
    cli.add_config_arguments(parser, TrainConfig, "training")
    cli.add_config_arguments(parser, CacheSettings, "training data (the patch cache)")
    cli.add_config_arguments(parser, ModelConfig, "model (the other fields are the paper's network)")
    run = parser.add_argument_group("run folder")
    run.add_argument("--resume", action="store_true",
                     help="continue the run in --run-dir from its newest complete checkpoint")
    run.add_argument("--overwrite", action="store_true",
                     help="delete the run in --run-dir (not its cache) and start a new one")
    return parser


def parse_args(argv=None, parser=None):
    from epi_orm_keras import cli
    from epi_orm_keras.config import CacheSettings, ModelConfig, TrainConfig

    parser = parser or build_parser()
    args = parser.parse_args(argv)
    cli.check_config_arguments(parser, args, TrainConfig)
    cli.check_config_arguments(parser, args, CacheSettings)
    cli.check_config_arguments(parser, args, ModelConfig)
    if args.resume and args.overwrite:
        parser.error("--resume and --overwrite exclude each other")
    return args


def resolve_config(args):
    """The TrainConfig to run: the saved one of the run folder with --resume
    (flags given override it), else the defaults with the flags given.

    Raises:
        RunFolderError: the run folder's config.json cannot be read.
    """
    from epi_orm_keras import cli, data_folder, plan
    from epi_orm_keras.config import CacheSettings, ModelConfig, TrainConfig
    from epi_orm_keras.run_folder import read_run_config

    given = cli.given_values(args, TrainConfig)
    data = cli.given_values(args, CacheSettings)
    model = cli.given_values(args, ModelConfig)
    run_dir = given.get("run_dir", TrainConfig.run_dir)
    base = read_run_config(run_dir) if args.resume else None
    if base is None:
        data_dir = data_folder.resolve_data_dir(data.pop("data_dir", None))
        base = TrainConfig(data=CacheSettings(data_dir=str(data_dir) if data_dir else None))
    elif "data_dir" in data:
        data["data_dir"] = str(data_folder.given_data_dir(data["data_dir"]))
    given.setdefault("backend", plan.AUTO)   # decided again, whatever the run used before
    if base.plan is not None and "precision" not in given:
        given["precision"] = base.execution.precision    # the checkpoints' precision
    depth = {k: model.get(k, getattr(base.model, k))
             for k in ("layer2_blocks", "mid_blocks", "res_blocks")}
    model["patch_width"] = data["patch_width"] = ModelConfig.patch_width_for(**depth)
    return dataclasses.replace(base, **given,
                               data=dataclasses.replace(base.data, **data),
                               model=dataclasses.replace(base.model, **model))


def choose_plan(cfg, resume: bool):
    """``cfg`` with its :class:`plan.ExecutionPlan` decided on the steps this
    run has left (:func:`plan.training_plan`) and said, before Keras is imported."""
    from epi_orm_keras import plan
    from epi_orm_keras.run_folder import newest_step

    done = newest_step(cfg.run_dir) if resume else 0
    chosen = plan.training_plan(cfg.precision, cfg.backend, cfg.jit_compile, cfg.steps - done,
                                cfg.distribute)
    for line in chosen.lines():
        print(line)
    return dataclasses.replace(cfg, plan=chosen.to_dict())


def _check_paths(args) -> str | None:
    """An error message for a path that cannot work, before any heavy work."""
    from epi_orm_keras import data_folder, formats
    from epi_orm_keras.config import TrainConfig

    cache = getattr(args, "cache", None)
    if cache and Path(cache).is_dir():
        return f"--cache {cache}: is a folder, expected a file path"
    if cache:
        try:
            formats.check_output_dir(Path(cache).parent, f"--cache {cache}: its folder")
        except OSError as exc:
            return one_line(exc)
    try:
        data_folder.given_data_dir(getattr(args, "data_dir", None))
        formats.check_output_dir(getattr(args, "run_dir", TrainConfig.run_dir), "--run-dir")
    except (EpiOrmError, OSError) as exc:
        return one_line(exc)
    from epi_orm_keras.presets import weights_file

    init = getattr(args, "init_weights", None)
    if init and not weights_file(init).is_file():
        return f"--init-weights {init}: no such file or preset"
    return None


def main(argv=None, hooks=None, parser=None) -> int:
    """Train as the command line says (module docstring).

    Args:
        argv: the flags (None: ``sys.argv``).
        hooks: a factory ``hooks(args) -> training.TrainingHooks``: the seam
            through which a study's CLI (``experiments/<study>/train.py``)
            trains with its transform or loss; None: the paper's recipe.
        parser: the study's parser (:func:`build_parser` plus its flags).

    Returns:
        The exit code: 0, 2 after a one-line error, 130 when interrupted.
    """
    from epi_orm_keras import backends, cli, memory

    cli.plain_warnings()
    args = parse_args(argv, parser)           # nothing up to select_backend imports Keras
    problem = _check_paths(args)
    if problem:
        return error_exit(problem)
    try:
        cfg = choose_plan(resolve_config(args), args.resume)
        backends.select_backend(cfg.execution.backend)
    except (EpiOrmError, OSError) as exc:
        return error_exit(exc)
    from epi_orm_keras.training import TrainingHooks, train

    try:
        memory.check_batch_memory(cfg.batch_size, cfg.model.filters, True, "--batch-size")
        result = train(cfg, resume=args.resume, overwrite=args.overwrite,
                       hooks=hooks(args) if hooks else TrainingHooks())
    except (EpiOrmError, OSError) as exc:    # OSError: a full disk, a read-only run folder
        return error_exit(exc)
    best = result["best_badpix"]
    best = "none yet (no epoch finished)" if best is None else f"{best:.2f} (best.keras)"
    print(f"step {result['step']}/{cfg.steps}; best {cfg.monitor} {best}; run in {cfg.run_dir}"
          + ("; interrupted: --resume continues it" if result["interrupted"] else ""))
    return 130 if result["interrupted"] else 0


if __name__ == "__main__":
    sys.exit(main())
