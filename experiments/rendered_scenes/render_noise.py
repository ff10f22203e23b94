"""Render noise against time: Cycles samples per pixel, with and without
OpenImageDenoise, for the renderer's default scenes (render/render_lightfields.py).

Runs in the renderer's environment:

    bash experiments/rendered_scenes/render/render.sh      # once: sets up .venv-render
    .venv-render/bin/python -m experiments.rendered_scenes.render_noise --size 128 --seeds 0 1

Each setting renders the centre view of each seed's scene; the error is the
RMS difference (8-bit grey levels, all channels) from a --reference-samples
render without denoising, and the time is the render's wall clock (building
the scene and its BVH excluded: the first render of each scene is the
reference). Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments.rendered_scenes.render import render_lightfields as render


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--samples", type=int, nargs="+", default=[4, 8, 16, 32, 64])
    parser.add_argument("--reference-samples", type=int, default=512)
    parser.add_argument("--texture-dir", default=None)
    args = parser.parse_args(argv)
    import imageio.v3 as iio

    from epi_orm_keras import lightfield

    texture_dir = lightfield.resolve_data_dir(args.texture_dir)
    textures = render.texture_images(texture_dir) if texture_dir else []
    rig = render.RigConfig(size=args.size)
    centre = rig.grid // 2
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            spec = render.sample_scene(seed, rig, len(textures))
            scene, camera, _ = render.build_scene(spec, rig, textures, args.reference_samples, False)
            reference = Path(tmp) / f"ref{seed}.png"
            render.render_view(scene, camera, rig, centre, centre, reference)
            ref = iio.imread(reference).astype(np.float64)
            for samples in args.samples:
                for denoise in (False, True):
                    scene.cycles.samples = samples
                    scene.cycles.use_denoising = denoise
                    path = Path(tmp) / f"s{seed}_{samples}_{denoise}.png"
                    start = time.perf_counter()
                    render.render_view(scene, camera, rig, centre, centre, path)
                    seconds = time.perf_counter() - start
                    rms = float(np.sqrt(np.mean((iio.imread(path).astype(np.float64) - ref) ** 2)))
                    rows.setdefault((samples, denoise), []).append((rms, seconds))
    scale = (512 / args.size) ** 2
    print(f"| samples | denoise | RMS error vs {args.reference_samples} spp (grey levels) | "
          f"s per {args.size}px view | s per 512px view (x{scale:g}, estimated) |")
    print("| --- | --- | --- | --- | --- |")
    for (samples, denoise), values in sorted(rows.items()):
        rms, seconds = np.mean(values, axis=0)
        print(f"| {samples} | {'yes' if denoise else 'no'} | {rms:.2f} | {seconds:.2f} | "
              f"{seconds * scale:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
