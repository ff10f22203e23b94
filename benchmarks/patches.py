"""Time cutting every interior patch pair of a scene (482x482 for HCI) and
report peak memory, against a re-creation of the original's per-pixel loop.

    python -m benchmarks.patches --scene cotton [--chunk 8192] [--loop-rows 8]

The original (epi_train.py / test script) slices one pixel at a time:
``row_views[:, y, x-14:x+15, :]`` and ``col_views[:, y-14:y+15, x, :]`` in a
Python double loop. The loop is timed on ``--loop-rows`` rows (its rate is
per pixel, so the full-scene time is extrapolated) and its patches are checked
against the vectorised ones.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
import tracemalloc

import numpy as np
import psutil

from epi_orm_keras import data_folder, epi, formats, hci
from epi_orm_keras.cli import error_exit
from epi_orm_keras.config import PatchConfig


def original_loop(rows, cols, ys_range, xs_range, margin):
    """Per-pixel slicing as the original code: float conversion per patch,
    ``np.float32((1/255) * patch)``."""
    scale = np.float32(1 / 255)
    out_x, out_y = [], []
    for y in ys_range:
        for x in xs_range:
            out_x.append(np.clip(rows[:, y, x - margin:x + margin + 1, :].astype(np.float32) * scale, 0, 1))
            out_y.append(np.clip(cols[:, y - margin:y + margin + 1, x, :].astype(np.float32) * scale, 0, 1))
    return np.stack(out_x), np.stack(out_y)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="cotton")
    parser.add_argument("--data-dir", default=None)
    parser.add_argument("--chunk", type=int, default=8192)
    parser.add_argument("--loop-rows", type=int, default=8)
    args = parser.parse_args(argv)
    patch = PatchConfig()
    try:
        lf = data_folder.load_scene(args.scene, data_folder.require_data_dir(args.data_dir))
    except formats.LightFieldError as exc:
        return error_exit(exc)
    rows, cols = lf.row_stack(), lf.col_stack()
    height, width = lf.shape
    m = patch.margin
    b = hci.EVAL_BORDER  # the HCI evaluation region: 482x482 of 512x512
    region = (b, height - b, b, width - b)
    n_pixels = (height - 2 * b) * (width - 2 * b)
    process = psutil.Process()
    rss0 = process.memory_info().rss

    tracemalloc.start()
    t0 = time.perf_counter()
    stacks = epi.stacks_from_light_field(lf, patch)
    checksum = 0.0
    for _, _, px, py in epi.iter_patch_pairs(stacks, args.chunk, region):
        checksum += float(px[:, 4, 14, 0].sum())
    vec_s = time.perf_counter() - t0
    _, vec_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_vec = process.memory_info().rss

    ys = range(b, b + args.loop_rows)
    xs = range(b, width - b)
    t0 = time.perf_counter()
    lx, ly = original_loop(rows, cols, ys, xs, m)
    loop_s = time.perf_counter() - t0
    loop_rate = lx.shape[0] / loop_s
    yy, xx = np.meshgrid(np.array(ys), np.array(xs), indexing="ij")
    vx, vy = epi.cut_patch_pairs(stacks, yy.ravel(), xx.ravel())
    equal = np.array_equal(vx, lx) and np.array_equal(vy, ly)

    print(f"machine: {platform.processor() or platform.machine()}, {psutil.cpu_count()} cores; "
          f"numpy {np.__version__}; date {time.strftime('%Y-%m-%d')}")
    print(f"scene {args.scene}: {n_pixels} interior patch pairs ({height - 2 * b}x{width - 2 * b})")
    print(f"vectorised (chunk {args.chunk}): {vec_s:.2f} s = {n_pixels / vec_s:,.0f} pairs/s; "
          f"peak traced memory {vec_peak / 2**20:.1f} MiB; RSS {rss_vec / 2**20:.0f} MiB "
          f"(+{(rss_vec - rss0) / 2**20:.0f})")
    print(f"original per-pixel loop ({lx.shape[0]} pixels): {loop_rate:,.0f} pairs/s -> "
          f"{n_pixels / loop_rate:.1f} s for the scene (extrapolated)")
    print(f"speed-up {loop_rate and (n_pixels / vec_s) / loop_rate:.1f}x; patches identical: {equal}")
    print(f"all pairs held at once would be {n_pixels * 2 * np.prod(patch.shape) * 4 / 2**30:.2f} GiB")


if __name__ == "__main__":
    sys.exit(main())
