"""A disparity (or confidence) map as the files a pipeline takes: PFM (the
benchmark's), a full-resolution colour PNG, a 16-bit PNG with its value
mapping beside it, and ``.npy``. Every file is written atomically.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from .formats import read_pfm, write_atomic, write_pfm

MAP_FORMATS = ("pfm", "png", "png16", "npy")
"""What ``--formats`` and :meth:`Prediction.save` write: PFM (float32, the
benchmark's), png (viridis over the scene's range, full size), png16
(uint16: ``lo + v / 65535 * (hi - lo)`` px, lo and hi in ``<name>.json``
beside it) and npy (float32)."""

def subfolder(kind: str, base: str = "disp_maps") -> str:
    """The folder of format ``kind`` under an output folder: ``base`` for PFM
    (``disp_maps``, the benchmark's), ``<base>_<kind>`` for the others."""
    return base if kind == "pfm" else f"{base}_{kind}"

_SUFFIX = {"pfm": ".pfm", "png": ".png", "png16": ".png", "npy": ".npy"}


def colour_png(values: np.ndarray, lo: float, hi: float, cmap: str = "viridis") -> bytes:
    """PNG bytes of ``values`` coloured over ``lo..hi``; NaN black."""
    import imageio.v3 as iio
    from matplotlib import colormaps

    scaled = np.clip((np.asarray(values, np.float64) - lo) / max(hi - lo, 1e-12), 0, 1)
    rgb = colormaps[cmap](np.nan_to_num(scaled))[..., :3]
    rgb[~np.isfinite(values)] = 0
    return iio.imwrite("<bytes>", np.rint(rgb * 255).astype(np.uint8), extension=".png")


def png16(values: np.ndarray, lo: float, hi: float) -> bytes:
    """16-bit grey PNG bytes: ``lo..hi`` to 0..65535 (NaN as 0)."""
    import imageio.v3 as iio

    scaled = np.clip((np.asarray(values, np.float64) - lo) / max(hi - lo, 1e-12), 0, 1)
    return iio.imwrite("<bytes>", np.rint(np.nan_to_num(scaled) * 65535).astype(np.uint16),
                       extension=".png")


def read_png16(path) -> np.ndarray:
    """float32 values of a :func:`write_map` 16-bit PNG, from the mapping beside it."""
    import imageio.v3 as iio

    path = Path(path)
    mapping = json.loads(path.with_suffix(".json").read_text())
    raw = iio.imread(path).astype(np.float64)
    return (mapping["lo"] + raw / 65535.0 * (mapping["hi"] - mapping["lo"])).astype(np.float32)


def write_map(folder, name: str, values: np.ndarray, lo: float, hi: float,
              formats=("pfm", "png"), what: str = "disparity (px)",
              base: str = "disp_maps") -> list[Path]:
    """Write ``values`` (H, W) as ``<folder>/<subfolder(f, base)>/<name><suffix>`` per format.

    Args:
        folder: the output folder.
        name: the scene's name.
        values: the map.
        lo, hi: the colour and 16-bit range (the scene's disparity range).
        formats: a subset of :data:`MAP_FORMATS`.
        what: what the values are, recorded beside a 16-bit PNG.
        base: the PFM's folder, which names the others (``confidence``).

    Returns:
        The files written.

    Raises:
        ValueError: an unknown format.
    """
    unknown = sorted(set(formats) - set(MAP_FORMATS))
    if unknown:
        raise ValueError(f"unknown map format(s) {unknown}; choose from {', '.join(MAP_FORMATS)}")
    folder = Path(folder)
    written = []
    for kind in formats:
        path = folder / subfolder(kind, base) / f"{name}{_SUFFIX[kind]}"
        if kind == "pfm":
            write_pfm(path, values)
        elif kind == "png":
            write_atomic(path, colour_png(values, lo, hi))
        elif kind == "png16":
            write_atomic(path, png16(values, lo, hi))
            mapping = {"values": what, "lo": lo, "hi": hi,
                       "decode": "lo + v / 65535 * (hi - lo); 0 also where the map is NaN"}
            write_atomic(path.with_suffix(".json"), json.dumps(mapping, indent=1).encode())
        else:
            buffer = io.BytesIO()
            np.save(buffer, np.asarray(values, np.float32))
            write_atomic(path, buffer.getvalue())
        written.append(path)
    return written


__all__ = ["MAP_FORMATS", "subfolder", "write_map", "read_png16", "read_pfm", "write_pfm",
           "colour_png", "png16"]
