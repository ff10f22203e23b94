"""Predict full-resolution disparity maps and score them with the HCI metrics.

Examples:
    epi-orm-evaluate --scene cotton                 # the bundled preset; bf16 where native
    epi-orm-evaluate --scene all --out outputs/all
    epi-orm-evaluate --lf-dir lytro/2067            # a capture of NNNN_RR_CC.png views
    epi-orm-evaluate --weights model.hdf5 --scene cotton   # the authors' Keras-2 file
    epi-orm-evaluate --weights epi_orm_hci model.hdf5 --scene cotton
    epi-orm-evaluate --scene cotton --tta           # median of 8 symmetries + confidence
    epi-orm-evaluate --scene cotton dino --submission outputs/submission.zip

Each scene writes disp_maps/<scene>.pfm, runtimes/<scene>.txt, figures/<scene>.png
(with --tta also confidence/<scene>.pfm), and the run metrics.json and table.txt.
With several --weights files every scene is scored with each: outputs go to
<out>/<label>/ (label: the file name without its suffix), <out>/metrics.json
holds them all, <out>/figures/compare_<scene>.png shows them side by side, and
the table has a row per weights file beside the paper's row.
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path


from epi_orm_keras.cli import error_exit
from epi_orm_keras.errors import EpiOrmError
from epi_orm_keras.config import DEFAULT_EVAL_OUT, EvaluateConfig
from epi_orm_keras.presets import BUNDLED_PRESET, PresetError, preset_folder

_WEIGHT_SUFFIXES = (".keras", ".hdf5", ".h5")


def weights_labels(paths) -> list[str]:
    """Short distinct labels for weights files: the name without its weights
    suffix, prefixed by the parent folder's name where names collide."""
    def stem(path):
        name = path.name
        for suffix in _WEIGHT_SUFFIXES:
            if name.endswith(suffix):
                return name[: -len(suffix)] or name
        return name

    labels = [stem(p) for p in paths]
    labels = [f"{p.parent.name}_{label}" if labels.count(label) > 1 and p.parent.name else label
              for p, label in zip(paths, labels)]
    seen = {}
    unique = []
    for label in labels:
        seen[label] = seen.get(label, 0) + 1
        unique.append(label if seen[label] == 1 else f"{label}_{seen[label]}")
    return unique


ESSENTIALS = ("scene", "lf_dir", "weights", "out", "tta", "formats", "overwrite")
"""The flags ``--help`` shows (``--help-all``: every one)."""


def parse_args(argv=None):
    """The :class:`~epi_orm_keras.config.EvaluateConfig` of the command line
    (its flags are the dataclass's fields; the module imports no Keras)."""
    from epi_orm_keras import cli

    parser = cli.parser_with_help(ESSENTIALS, description=__doc__,
                                  epilog="--help-all lists every flag.")
    cli.add_config_arguments(parser, EvaluateConfig, "evaluation")
    args = parser.parse_args(argv)
    cli.check_config_arguments(parser, args, EvaluateConfig)
    cfg = EvaluateConfig(**cli.given_values(args, EvaluateConfig))
    if cfg.submission is not None and len(cfg.weights) > 1:
        parser.error("--submission takes the maps of one weights file; got "
                     f"{len(cfg.weights)} --weights")
    if cfg.submission is not None and cfg.submission.suffix != ".zip":
        parser.error(f"--submission {cfg.submission}: expected a .zip file name")
    return cfg


def _scene_sources(args):
    """``(synthetic seed or None, [scene folders])`` to evaluate, every name
    resolved and every output name checked for a collision before anything is
    read or loaded, so that a typo fails at once.

    Raises:
        LightFieldError: a missing folder, an unknown scene, two scenes of one name.
    """
    from epi_orm_keras import data_folder, formats

    for folder in args.lf_dir:
        if not folder.is_dir():
            raise formats.LightFieldError(f"--lf-dir {folder}: light-field folder not found")
    data_dir = data_folder.resolve_data_dir(args.data_dir)
    scenes = args.scene
    generated = None
    if args.synthetic or (not scenes and not args.lf_dir and data_dir is None):
        if not args.synthetic:
            print(f"no dataset found ({data_folder.data_dir_hint()}): evaluating a generated "
                  f"synthetic scene (seed {args.synthetic_seed}) with exact GT")
        generated = args.synthetic_seed
    elif not scenes and not args.lf_dir:
        scenes = ("cotton",)
        print("no --scene or --lf-dir given: evaluating cotton, a reported scene of the paper "
              "whose GT is in the benchmark's training/ folder")
    paths = []
    if scenes:
        if data_dir is None:
            raise formats.LightFieldError(f"no dataset folder for --scene "
                                          f"{' '.join(scenes)}: {data_folder.data_dir_hint()}")
        names = sorted(data_folder.list_scenes(data_dir)) if tuple(scenes) == ("all",) else scenes
        paths = [data_folder.find_scene(name, data_dir) for name in names]
    # "." and ".." name no scene: outputs are named by the folder's real name.
    paths += [p.resolve() if p.name in ("", ".", "..") else p for p in args.lf_dir]
    # Outputs are named by the folder's name: two folders of one name would overwrite each other.
    by_name = {}
    for path in paths:
        other = by_name.get(path.name)
        if other is not None and other.resolve() == path.resolve():
            continue                                    # one folder named twice
        if other is not None or (generated is not None and path.name == f"synthetic_{generated}"):
            raise formats.LightFieldError(
                f"two scenes named {path.name!r}: {other or 'the --synthetic scene'} and "
                f"{path}; their outputs (disp_maps/{path.name}.pfm, ...) would overwrite each "
                "other: rename one folder")
        by_name[path.name] = path
    return generated, list(by_name.values())


def _light_fields(generated, paths):
    """The LightFields of :func:`_scene_sources`, read one at a time."""
    from epi_orm_keras import lightfield, synthetic

    if generated is not None:
        yield synthetic.generate_light_field(generated)
    for path in paths:
        yield lightfield.read_light_field(path)


def _output_folder(args) -> Path:
    """The folder this run writes: ``--out``, or the default, which becomes
    the first free ``<out>_2``, ``<out>_3``, ... when it holds anything
    (:mod:`output_folder` decides what may be written and emptied)."""
    from epi_orm_keras import output_folder

    if args.out is not None:
        return args.out
    out = output_folder.free_default(DEFAULT_EVAL_OUT)
    if out != DEFAULT_EVAL_OUT:
        print(f"{DEFAULT_EVAL_OUT} holds an earlier evaluation: writing {out.name} beside it")
    return out


def _inputs(args, scene_paths, paths) -> list:
    """Every path this run reads, which ``--out`` must neither be nor hold."""
    from epi_orm_keras import data_folder

    inputs = list(scene_paths) + [p for p in paths if p.exists()]
    data_dir = data_folder.resolve_data_dir(args.data_dir)
    return inputs + ([data_dir] if data_dir is not None else [])


def main(argv=None, scene_model=None) -> int:
    """Evaluate as the command line says (module docstring).

    Args:
        argv: the flags (None: ``sys.argv``).
        scene_model: the seam through which a study changes the network per
            scene from above (test-time adaptation, a frozen study: EXPERIMENTS.md):
            ``scene_model(trained, lf, batch_size, policy) -> (model, record)``
            returns the model to predict ``lf`` with (BN not folded) and a
            record (``"label"`` appended to the row's name, ``"seconds"``
            added to the runtime, the rest written to metrics.json), or
            (None, None) for the weights as they are. None: the paper's path.

    Returns:
        The exit code: 0, or 2 after a one-line error.
    """
    from epi_orm_keras import backends, cli, output_folder

    cli.plain_warnings()
    args = parse_args(argv)
    paths = list(args.weights) or [Path(BUNDLED_PRESET)]
    if args.from_run is not None:
        return _zip_earlier_run(args)
    try:
        generated, scene_paths = _scene_sources(args)     # names checked before Keras starts
        for path in paths:
            try:
                found = preset_folder(path)
            except PresetError as exc:
                raise PresetError(f"--weights {exc}") from None
            if found is None and not path.is_file():
                raise PresetError(f"--weights {path}: no such file or preset")
        sources = _map_sources(args, generated, scene_paths)     # refused before any model
        if args.submission is not None:
            _check_submission_names(args, generated, scene_paths)
        out = _output_folder(args)
        inputs = _inputs(args, scene_paths, paths)
        output_folder.check_out(out, inputs)           # refused before Keras starts
        backend, backend_reason = backends.select_inference_backend(args.backend)
    except (EpiOrmError, OSError) as exc:
        return error_exit(exc)
    try:
        with _sigterm_as_interrupt(), output_folder.claim(out, args.overwrite, inputs) as out:
            return _run(args, paths, sources, generated, scene_paths, out, backend,
                        backend_reason, scene_model)
    except (EpiOrmError, OSError) as exc:   # OSError: a refused --out, a full disk
        return error_exit(exc)
    except KeyboardInterrupt:        # Ctrl-C: what finished is kept, an empty --out removed
        scenes = _finished_scenes(out)
        kept = f"scenes kept in {out}: {', '.join(scenes)}" if scenes else "no scene finished"
        print(f"interrupted: {kept}", file=sys.stderr)
        return 130


def _zip_earlier_run(args) -> int:
    """``--from-run DIR --submission ZIP``: the benchmark's zip of an earlier run."""
    from epi_orm_keras import submission

    if args.submission is None:
        return error_exit("--from-run zips an earlier run's maps: it needs --submission ZIP")
    folder = args.from_run
    scenes = submission.scenes_in(folder)
    if not scenes:
        return error_exit(f"--from-run {folder}: no disp_maps/<scene>.pfm in it")
    try:
        lacking = submission.write_submission(folder, scenes, args.submission)
    except submission.SubmissionError as exc:
        return error_exit(f"--submission {args.submission}: {exc}")
    except OSError as exc:
        return error_exit(exc)
    print(f"submission {args.submission}: {', '.join(scenes)} from {folder}, checked and zipped"
          + (f"; the benchmark also scores {', '.join(lacking)}" if lacking else ""))
    return 0


def _check_submission_names(args, generated, scene_paths) -> None:
    """``--submission``'s scenes checked before any model loads.

    Raises:
        SubmissionError: a scene the benchmark does not score.
    """
    from epi_orm_keras import submission

    names = [p.name for p in scene_paths] + ([f"synthetic_{generated}"] if generated is not None
                                            else [])
    try:
        submission.check_scene_names(names)
    except submission.SubmissionError as exc:
        raise submission.SubmissionError(f"--submission {args.submission}: {exc}") from None


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """Meanwhile SIGTERM ends an evaluation as Ctrl-C does (finished scenes
    kept, one line); the previous handler comes back after."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _finished_scenes(out) -> list:
    """The scenes ``out/metrics.json`` holds (written after each scene)."""
    import json

    try:
        return list(dict.fromkeys(r["scene"] for r in json.loads(
            (Path(out) / "metrics.json").read_text())["scenes"]))
    except (OSError, ValueError, KeyError, TypeError):
        return []


def _map_sources(args, generated, scene_paths) -> list:
    """The ``--maps`` sources, each map of each scene read and checked now.

    Raises:
        LightFieldError: a source or map that cannot be scored (named).
    """
    from epi_orm_keras import lightfield, published

    sources = [published.open_source(path) for path in args.maps]
    labels = set(weights_labels(list(args.weights) or [Path(BUNDLED_PRESET)]))
    for source in sources:
        if source.label in labels:
            raise published.MapError(f"--maps {source.path}: its label {source.label!r} is "
                                     "taken by another weights file or map; rename one")
        labels.add(source.label)
        for path in scene_paths:
            shape = lightfield.read_light_field(path, views=[(4, 4)], load_gt=False).shape
            source.read(path.name, shape)
    if sources and generated is not None:
        print("--maps: the generated synthetic scene has no published maps")
    return sources


def _run(args, paths, sources, generated, scene_paths, out, backend, backend_reason,
         scene_model) -> int:
    """:func:`main` once ``out`` is held."""
    from epi_orm_keras import comparison, formats, plan, reports, symmetry

    precision, reason = plan.resolve_precision(args.precision)
    print(f"precision {precision} ({reason}); backend {backend} ({backend_reason})")
    entries = comparison.load_entries(args, weights_labels(paths), paths, out, precision, reason)
    symmetries = symmetry.SYMMETRIES if args.tta else None
    if symmetries:
        print(f"--tta: each pixel the median over {len(symmetries)} symmetric copies of its "
              "patches; their spread gives confidence/<scene>.pfm")
    described = [e.description for e in entries] + [
        {"label": source.label, "path": str(source.path), "source": "published maps",
         "format": "submission" if source.submission else "maps"} for source in sources]
    results = []
    table = reports.format_table(results)
    for lf in _light_fields(generated, scene_paths):
        copies = f" x {len(symmetries)} copies" if symmetries else ""
        centre = lf.files.get((lf.grid // 2, lf.grid // 2))
        centre = f" (centre {centre.name})" if centre is not None else ""
        print(f"{lf.name}: {lf.shape[0]}x{lf.shape[1]}, {len(lf.views)} views{centre}, "
              f"{lf.shape[0] * lf.shape[1]:,} pixels{copies}")
        comparison.evaluate_scene(args, lf, entries, sources, results, out, symmetries, scene_model)
        # After every scene, so that an interrupted run keeps the scenes it finished.
        reports.write_metrics(results, out / "metrics.json", weights=described)
        table = reports.format_table(results)
        regions = reports.toolkit_table(results)
        table += f"\n\n{regions}" if regions else ""
        formats.write_atomic(out / "table.txt", (table + "\n").encode())
    if args.submission is not None:
        _write_submission(args, entries[0].out, results)
    print(table)
    print(f"outputs in {out}")
    return 0


def _write_submission(args, folder, results) -> None:
    """Write and report ``--submission`` from the maps in ``folder``.

    Raises:
        SubmissionError: the maps do not form a valid submission.
    """
    from epi_orm_keras import submission

    scenes = [r.scene for r in results]
    try:
        lacking = submission.write_submission(folder, scenes, args.submission)
    except submission.SubmissionError as exc:
        raise submission.SubmissionError(f"--submission {args.submission}: {exc}") from None
    print(f"submission {args.submission}: {', '.join(sorted(set(scenes)))} checked and zipped"
          + (f"; the benchmark also scores {', '.join(lacking)}" if lacking else ""))


if __name__ == "__main__":
    sys.exit(main())
