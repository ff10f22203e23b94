"""evaluate.py's prediction path against the network alone, in fp32 and bf16,
on a band of rows of a real scene:

    python -m benchmarks.prediction_path --scene cotton --rows 100 196

Prints, per precision, the pixels/s of ``inference.predict_maps`` (patches
cut in a worker thread while the network runs, as evaluate.py predicts) and
of ``inference.predict_patches`` on patches cut beforehand (what
benchmarks/speed.py times), and the bf16/fp32 ratio of each.
"""

from __future__ import annotations

import argparse
import sys
import time

from epi_orm_keras.cli import error_exit


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="cotton")
    parser.add_argument("--data-dir", default=None, help="HCI root (default $EPI_ORM_DATA)")
    parser.add_argument("--weights", default="epi_orm_hci")
    parser.add_argument("--rows", type=int, nargs=2, default=(100, 196), metavar=("FIRST", "END"))
    args = parser.parse_args(argv)
    from epi_orm_keras import data_folder, lightfield

    try:
        data_dir = data_folder.require_data_dir(args.data_dir)
        lf = data_folder.load_scene(args.scene, data_dir)
    except lightfield.LightFieldError as exc:
        return error_exit(exc)
    first, end = args.rows
    if not 0 <= first < end <= lf.shape[0]:
        return error_exit(f"--rows {first} {end}: outside the scene's 0..{lf.shape[0]}")
    import numpy as np

    from epi_orm_keras import backends, plan

    backends.select_backend(None)
    from epi_orm_keras import epi, inference, weights

    model = weights.load_model_file(args.weights)
    stacks = epi.stacks_from_light_field(lf, model.model_config.patch)
    ys, xs = np.mgrid[first:end, 0:lf.shape[1]]
    n = ys.size
    rates = {}
    for precision in ("fp32", "bf16"):
        fast = inference.inference_model(model, dtype=plan.dtype_policy_name(precision))
        inference.predict_maps(fast, stacks, progress=False, region=(0, 2, 0, lf.shape[1]))
        t0 = time.perf_counter()
        inference.predict_maps(fast, stacks, progress=False, region=(first, end, 0, lf.shape[1]))
        path = n / (time.perf_counter() - t0)
        px, py = epi.cut_patch_pairs(stacks, ys.ravel(), xs.ravel())
        t0 = time.perf_counter()
        inference.predict_patches(fast, px, py, inference.DEFAULT_BATCH)
        alone = n / (time.perf_counter() - t0)
        rates[precision] = (path, alone)
        print(f"{precision}: evaluate's path {path:,.0f} px/s; network on cut patches "
              f"{alone:,.0f} px/s ({n:,} pixels of {lf.name})", flush=True)
    print(f"bf16 / fp32: evaluate's path {rates['bf16'][0] / rates['fp32'][0]:.2f}x, "
          f"network alone {rates['bf16'][1] / rates['fp32'][1]:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
