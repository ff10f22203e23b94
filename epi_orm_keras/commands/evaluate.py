"""Predict full-resolution disparity maps and score them with the HCI metrics.

Examples:
    python evaluate.py --scene cotton
    python evaluate.py --scene all --out outputs/eval
    python evaluate.py --lf-dir ../shared/lytro/2067
    python evaluate.py --weights model.hdf5 --scene cotton   # the authors' Keras-2 file
    python evaluate.py --weights weights/epi_orm_hci.keras model.hdf5 --scene cotton
    python evaluate.py --scene cotton --tta        # median over the 8 light-field symmetries

With several --weights files every scene is scored with each: outputs go to
<out>/<label>/ (label: the file name without its suffix), <out>/metrics.json
holds them all, <out>/figures/compare_<scene>.png shows them side by side, and
the table has a row per weights file beside the paper's row.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from epi_orm_keras.presets import BUNDLED_PRESET, PresetError, preset_folder

_WEIGHT_SUFFIXES = (".keras", ".hdf5", ".h5")


def parse_args(argv=None):
    """The :class:`~epi_orm_keras.config.EvaluateConfig` of the command line
    (its flags are the dataclass's fields; the module imports no Keras)."""
    from epi_orm_keras import cli
    from epi_orm_keras.config import EvaluateConfig

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    cli.add_config_arguments(parser, EvaluateConfig, "evaluation")
    args = parser.parse_args(argv)
    cli.check_config_arguments(parser, args, EvaluateConfig)
    return EvaluateConfig(**cli.given_values(args, EvaluateConfig))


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


def _light_fields(args):
    """Yield LightFields lazily (one in memory at a time); every scene name is
    resolved, and every output name checked for a collision, before the first
    is read, so a typo fails before any work."""
    from epi_orm_keras import formats, lightfield, synthetic

    for folder in args.lf_dir:
        if not folder.is_dir():
            raise formats.LightFieldError(f"--lf-dir {folder}: light-field folder not found")
    data_dir = lightfield.resolve_data_dir(args.data_dir)
    scenes = args.scene
    generated = None
    if args.synthetic or (not scenes and not args.lf_dir and data_dir is None):
        if not args.synthetic:
            print("no dataset found (set --data-dir or $EPI_ORM_DATA): evaluating a generated "
                  f"synthetic scene (seed {args.synthetic_seed}) with exact GT")
        generated = f"synthetic_{args.synthetic_seed}"
    elif not scenes and not args.lf_dir:
        scenes = ("cotton",)
        print("no --scene or --lf-dir given: evaluating cotton, a reported scene of the paper "
              "whose GT is in the benchmark's training/ folder")
    paths = []
    if scenes:
        if data_dir is None:
            raise formats.LightFieldError("no dataset folder: pass --data-dir or set $EPI_ORM_DATA")
        names = sorted(lightfield.list_scenes(data_dir)) if tuple(scenes) == ("all",) else scenes
        paths = [lightfield.find_scene(name, data_dir) for name in names]
    paths += list(args.lf_dir)
    # Outputs are named by the folder's name: two folders of one name would overwrite each other.
    by_name = {}
    for path in paths:
        other = by_name.get(path.name)
        if other is not None and other.resolve() == path.resolve():
            continue                                    # one folder named twice
        if other is not None or path.name == generated:
            raise formats.LightFieldError(
                f"two scenes named {path.name!r}: {other or 'the --synthetic scene'} and "
                f"{path}; their outputs (disp_maps/{path.name}.pfm, ...) would overwrite each "
                "other: rename one folder")
        by_name[path.name] = path
    if generated:
        yield synthetic.generate_light_field(args.synthetic_seed)
    for path in by_name.values():
        yield lightfield.read_light_field(path)


def _order_source(args, report) -> str:
    if args.input_y_order:
        return "set by --input-y-order"
    if report is not None:
        return "default for an original Keras-2 file: the authors' test-script layout"
    return "recorded with the weights: the layout they were trained on"


def main(argv=None, scene_model=None) -> int:
    """Evaluate as the command line says (module docstring).

    Args:
        argv: the flags (None: ``sys.argv``).
        scene_model: the seam through which a study changes the network per
            scene from above (``experiments/self_training/adapt.py``):
            ``scene_model(trained, lf, batch_size, policy) -> (model, record)``
            returns the model to predict ``lf`` with (BN not folded) and a
            record (``"label"`` appended to the row's name, ``"seconds"``
            added to the runtime, the rest written to metrics.json), or
            (None, None) for the weights as they are. None: the paper's path.

    Returns:
        The exit code: 0, or 2 after a one-line error.
    """
    args = parse_args(argv)
    from epi_orm_keras import runtime

    try:
        runtime.select_backend(args.backend)
    except runtime.RuntimeSettingError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from epi_orm_keras import evaluation, formats, inference, symmetry, weights

    precision, reason = runtime.resolve_precision(args.mixed_precision)
    if args.mixed_precision == "auto":
        print(f"--mixed-precision auto: {precision} ({reason})")
    policy = runtime.dtype_policy_name(precision)
    paths = list(args.weights) or [Path(BUNDLED_PRESET)]
    for path in paths:
        try:
            if preset_folder(path) is None and not path.is_file():
                print(f"error: --weights {path}: no such file or preset", file=sys.stderr)
                return 2
        except PresetError as exc:
            print(f"error: --weights {exc}", file=sys.stderr)
            return 2
    try:
        formats.check_output_dir(args.out, "--out")
    except OSError as exc:
        print(f"error: {formats.os_error_line(exc)}", file=sys.stderr)
        return 2
    entries = []
    for label, path in zip(weights_labels(paths), paths):
        try:
            reports = []
            trained = weights.load_model_file(path, input_y_order=args.input_y_order,
                                              report=reports.append)
            model = inference.inference_model(trained, fold=not args.keep_batch_norm,
                                              dtype=policy)
        except weights.WeightsError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        report = reports[0] if reports else None
        cfg = trained.model_config
        if report is not None:
            print(report.summary())
        source = _order_source(args, report)
        print(f"{label}: input_y view order {cfg.input_y_order} ({source})")
        out = args.out / label if len(paths) > 1 else args.out
        entries.append({"label": label, "model": model, "trained": trained, "cfg": cfg,
                        "out": out, "description": {
                            "label": label, "path": str(path), "out": str(out),
                            "input_y_order": cfg.input_y_order, "input_y_order_source": source,
                            "format": "keras2" if report is not None else "keras3",
                            "precision": precision, "precision_reason": reason}})
    symmetries = symmetry.SYMMETRIES if args.tta else None
    if symmetries:
        print(f"--tta: each pixel the median over {len(symmetries)} symmetric copies of its "
              "patches")
    described = [e["description"] for e in entries]
    results = []
    table = evaluation.format_table(results)
    try:
        for lf in _light_fields(args):
            print(f"{lf.name}: {lf.shape[0]}x{lf.shape[1]}, {len(lf.views)} views")
            compared = []
            for entry in entries:
                model, changed = entry["model"], None
                if scene_model is not None:
                    student, changed = scene_model(entry["trained"], lf, args.batch_size, policy)
                    if student is not None:
                        model = inference.inference_model(student, fold=not args.keep_batch_norm)
                result = evaluation.evaluate_light_field(
                    model, lf, entry["out"], args.batch_size,
                    progress=not args.no_progress, patch=entry["cfg"].patch,
                    symmetries=symmetries,
                    extra_runtime_s=changed["seconds"] if changed else 0.0)
                # A study's figures are rows of their own, never the paper comparison.
                result["weights"] = entry["label"] + (changed["label"] if changed else "")
                if changed:
                    result["study"] = changed
                results.append(result)
                compared.append((entry["label"], result["disparity"], result.get("metrics")))
                if len(entries) > 1:
                    own = [r for r in results if r["weights"] == result["weights"]]
                    evaluation.write_metrics(own, entry["out"] / "metrics.json",
                                             weights=[entry["description"]])
                result.pop("disparity")
            if len(entries) > 1:
                evaluation.comparison_figure(lf, compared,
                                             args.out / "figures" / f"compare_{lf.name}.png")
            # After every scene, so that an interrupted run keeps the scenes it finished.
            evaluation.write_metrics(results, args.out / "metrics.json", weights=described)
            table = evaluation.format_table(results)
            formats.write_atomic(args.out / "table.txt", (table + "\n").encode())
    except formats.LightFieldError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:           # a full disk, a read-only --out: one line, no traceback
        print(f"error: {formats.os_error_line(exc)}", file=sys.stderr)
        return 2
    print(table)
    print(f"outputs in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
