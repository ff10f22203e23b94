"""Pixel sets the studies and benchmarks/tta.py score weights on: the
validation pixels as training draws them, cotton's every-5th pixel (reported
only) and pixels of rendered scenes. Each entry is ``(stacks, labels (N,),
ys (N,), xs (N,))``, re-viewed in each model's view order when scored.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path


PIXEL_SETS = ("antinous_holdout", "synthetic_val", "cotton (every 5th pixel; reported only)")
"""The pixel sets of :func:`pixel_sets`, in its order."""


def pixel_sets(data_dir: Path, out: Path, n_pixels: int, seed: int) -> dict:
    """``{name: (stacks, labels (N,), ys (N,), xs (N,))}``: the validation
    pixels of ``synthetic_val`` and ``antinous_holdout`` (as training draws
    them with ``--seed``) and cotton's every-5th pixel sample."""
    import numpy as np

    from epi_orm_keras import cache, epi, hci, lightfield, sources
    from epi_orm_keras.config import PatchConfig
    from epi_orm_keras.validation import validation_pixels

    settings = cache.CacheSettings(data_dir=str(data_dir), refocus=0, synthetic=0,
                                   holdout_scenes=("antinous",))
    path = cache.ensure_cache(out / f"cache_{sources.fingerprint(settings)[:12]}.h5", settings)
    loaded = cache.load_cache(path, PatchConfig().input_y_order)
    sets = {}
    for scene, ys, xs in validation_pixels(loaded.val, n_pixels, hci.EVAL_BORDER, seed):
        (level,) = scene.levels
        sets[scene.name] = (level.stacks, level.label[ys, xs], ys, xs)
    lf = lightfield.load_scene("cotton", data_dir)
    border = hci.EVAL_BORDER
    grid = np.arange(border, lf.shape[0] - border, 5)
    ys, xs = (a.ravel() for a in np.meshgrid(grid, grid, indexing="ij"))
    stacks = epi.stacks_from_light_field(lf, PatchConfig())
    sets["cotton (every 5th pixel; reported only)"] = (stacks, lf.gt_disp[ys, xs], ys, xs)
    return sets


def rendered_sets(render_dir: Path, n_per_scene: int, seed: int = 0) -> dict:
    """``{scene: (stacks, labels, ys, xs)}``: ``n_per_scene`` pixels of each
    rendered scene folder (with GT) under ``render_dir``, drawn with numpy's
    ``seed`` from the HCI evaluation region (border excluded)."""
    import numpy as np

    from epi_orm_keras import epi, hci, lightfield
    from epi_orm_keras.config import PatchConfig
    from epi_orm_keras.hci import GT_FILE

    folders = sorted(p for p in Path(render_dir).iterdir() if (p / GT_FILE).is_file())
    if not folders:
        raise lightfield.LightFieldError(f"{render_dir}: no scene folder with {GT_FILE} in it")
    rng = np.random.default_rng(seed)
    sets = {}
    for folder in folders:
        lf = lightfield.read_light_field(folder)
        border = hci.EVAL_BORDER
        ys, xs = np.mgrid[border:lf.shape[0] - border, border:lf.shape[1] - border]
        ys, xs = ys.ravel(), xs.ravel()
        keep = np.isfinite(lf.gt_disp[ys, xs])
        pick = rng.choice(int(keep.sum()), n_per_scene, replace=False)
        ys, xs = ys[keep][pick], xs[keep][pick]
        sets[folder.name] = (epi.stacks_from_light_field(lf, PatchConfig()), lf.gt_disp[ys, xs], ys, xs)
    return sets


def in_model_order(model, stacks):
    """``stacks`` viewed in ``model``'s ``input_y`` order (the sets are cut for any model)."""
    from epi_orm_keras.model import config_from_model

    return dataclasses.replace(stacks, input_y_order=config_from_model(model).input_y_order)


def symmetric_set_predictions(model, pixel_set, batch_size: int):
    """((8, N) predictions of the symmetric copies, identity first; (N,) labels)
    of a :func:`pixel_sets` entry, cut in the model's order."""
    from epi_orm_keras import epi, symmetry
    from epi_orm_keras.inference import symmetric_predictions

    stacks, labels, ys, xs = pixel_set
    px, py = epi.cut_patch_pairs(in_model_order(model, stacks), ys, xs)
    return symmetric_predictions(model, px, py, batch_size, symmetry.SYMMETRIES), labels
