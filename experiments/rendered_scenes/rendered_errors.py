"""Where the networks fail on the rendered validation set: the errors of its
8,192 pixels (``score_validation.py --render-dirs``, the same draw) split by
what each pixel shows, from the scene's own record (``scene.json``, the
per-pixel ``object_index.npy`` of ``render/render.sh``) and the centre view:

* class: the backdrop (object 0, the card behind the scene), stripes (the
  "wave" material: a one-directional texture, ambiguous along its stripes),
  glossy (roughness < 0.3 or metallic > 0: reflections move with the view)
  and the other, matte objects;
* texture: quartiles of the local contrast (the centre view's grey-level
  gradient, averaged over 9x9 pixels), pooled over the scenes.

    python -m experiments.rendered_scenes.rendered_errors --render-dir runs/render_val \\
        --weights weights/epi_orm_hci.keras experiments/self_training/student.keras \\
        --out results/rendered_errors.json

Single prediction, bf16, BN folded; BadPix 0.07 and mean signed error per
group; results also printed as a Markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path

from epi_orm_keras.config import MAX_BATCH, VAL_BATCH
from experiments import checks

os.environ.setdefault("KERAS_BACKEND", "tensorflow")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

GLOSSY_ROUGHNESS = 0.3
CLASSES = ("backdrop", "stripes", "glossy", "matte")
TEXTURE_WINDOW = 9


def pixel_classes(folder: Path, ys, xs):
    """Class index (into :data:`CLASSES`) of each pixel, from the scene's record."""
    import numpy as np

    objects = json.loads((folder / "scene.json").read_text())["objects"]
    index = np.load(folder / "object_index.npy")[ys, xs]
    classes = np.full(index.shape, CLASSES.index("matte"))
    for k, obj in enumerate(objects):
        material = obj["material"]
        if k == 0:
            kind = "backdrop"
        elif material["kind"] == "wave":
            kind = "stripes"
        elif material["roughness"] < GLOSSY_ROUGHNESS or material["metallic"] > 0:
            kind = "glossy"
        else:
            continue
        classes[index == k] = CLASSES.index(kind)
    return classes


def local_contrast(centre, ys, xs):
    """Mean grey-level gradient magnitude over a window around each pixel."""
    import numpy as np

    grey = centre.astype(np.float32).mean(axis=-1)
    gy, gx = np.gradient(grey)
    r = TEXTURE_WINDOW // 2
    padded = np.pad(np.hypot(gx, gy), r + 1, mode="edge")
    sums = padded.cumsum(axis=0).cumsum(axis=1)
    w = TEXTURE_WINDOW
    box = sums[w:, w:] - sums[:-w, w:] - sums[w:, :-w] + sums[:-w, :-w]   # (H+1, W+1)
    return box[ys, xs] / (w * w)


def group_figures(errors, groups: dict) -> dict:
    """``{group: {pixels, share, badpix_0.07, mean_error}}`` for boolean masks."""
    import numpy as np

    out = {}
    for name, mask in groups.items():
        e = errors[mask]
        out[name] = {"pixels": int(mask.sum()), "share": float(100 * mask.mean()),
                     "badpix_0.07": float(100 * np.mean(np.abs(e) > 0.07)) if e.size else None,
                     "mean_error": float(e.mean()) if e.size else None}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--render-dir", type=Path, required=True)
    parser.add_argument("--weights", type=Path, nargs="+", required=True)
    parser.add_argument("--out", type=Path, required=True,
                        help="JSON record (e.g. experiments/rendered_scenes/rendered_errors.json)")
    parser.add_argument("--batch-size", type=checks.bounded(int, 1, MAX_BATCH), default=VAL_BATCH)
    checks.add_precision_argument(parser)
    args = parser.parse_args(argv)

    return checks.run(lambda: _errors(args))


def _errors(args) -> int:

    checks.positive(args.batch_size, "--batch-size")
    checks.folders([args.render_dir], "--render-dir")
    checks.output_file(args.out)
    from epi_orm_keras import runtime

    runtime.select_backend(None)
    args.precision = checks.resolve_precision(args.precision)
    loaded = checks.loaded_models(args.weights)

    import numpy as np
    from experiments.self_training.score_validation import RENDERED_PIXELS
    from experiments.pixel_sets import rendered_sets

    from epi_orm_keras import epi, formats
    from epi_orm_keras.inference import inference_model, predict_batches

    sets = rendered_sets(args.render_dir, RENDERED_PIXELS)
    classes, contrast = [], []
    for name, (stacks, _, ys, xs) in sets.items():
        folder = args.render_dir / name
        classes.append(pixel_classes(folder, ys, xs))
        # The centre view, from the stacks already read (not the views again).
        centre = stacks.rows[:, stacks.n_views // 2, stacks.margin:stacks.margin + stacks.shape[1]]
        contrast.append(local_contrast(centre, ys, xs))
    classes, contrast = np.concatenate(classes), np.concatenate(contrast)
    edges = np.quantile(contrast, [0, 0.25, 0.5, 0.75, 1])
    groups = {name: classes == i for i, name in enumerate(CLASSES)}
    for q in range(4):
        upper = contrast <= edges[q + 1] if q == 3 else contrast < edges[q + 1]
        groups[f"contrast q{q + 1} ({edges[q]:.1f}-{edges[q + 1]:.1f})"] = (
            (contrast >= edges[q]) & upper)
    groups["all"] = np.ones(classes.shape, dtype=bool)

    results = {}
    for path, model in zip(args.weights, loaded):
        cfg = model.model_config
        model = inference_model(model, dtype=runtime.dtype_policy_name(args.precision))
        errors = []
        for stacks, labels, ys, xs in sets.values():
            stacks = dataclasses.replace(stacks, input_y_order=cfg.input_y_order)
            px, py = epi.cut_patch_pairs(stacks, ys, xs)
            pred = predict_batches(model, px, py, args.batch_size)
            errors.append(pred - labels)
        results[str(path)] = group_figures(np.concatenate(errors), groups)
    formats.write_atomic(args.out, json.dumps(results, indent=2).encode())

    print("| group | share of pixels | " + " | ".join(str(p) for p in args.weights) + " |")
    print("| --- | --- |" + " --- |" * len(args.weights))
    for group in groups:
        first = results[str(args.weights[0])][group]
        cells = [f"{results[str(p)][group]['badpix_0.07']:.1f} "
                 f"({results[str(p)][group]['mean_error']:+.3f})" for p in args.weights]
        print(f"| {group} | {first['share']:.1f}% | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
