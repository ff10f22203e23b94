"""EPI patch pairs exactly as the original cuts them (paper Sec. 3.1).

For a centre pixel (y, x) of the centre view:

* ``input_x`` = row-views[:, y, x-14:x+15, :]  (9, 29, 3), view axis left view first;
* ``input_y`` = column-views[:, y-14:y+15, x, :]  (9, 29, 3), view axis top view
  first ("top-first", the authors' training code), or reversed, bottom view
  first ("bottom-first", the authors' test script, which rotates a (29, 9)
  slice with ``np.rot90``); see :data:`config.INPUT_Y_ORDERS`;

values times float32(1/255), clipped to [0, 1]. :func:`cut_patch_pairs` is the one
function training, validation and inference use; the order is a property of the
stacks (from the weights' :class:`~epi_orm_keras.config.PatchConfig`). Pixels
within ``margin`` of an edge are served by edge padding, so full-resolution maps
are possible.

Internally the stacks are kept in a gather-friendly layout (:class:`EPIStacks`):
``rows`` (H, V, W + 2m, C) and ``cols`` (W, V, H + 2m, C), so that one patch is
a contiguous-per-view slice and a batch is a single fancy-indexing gather.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .config import TRAINING_ORDER, PatchConfig, check_input_y_order

GREY_LEVELS = 255.0
INV_GREY_LEVELS = np.float32(1.0 / GREY_LEVELS)


@dataclasses.dataclass(frozen=True)
class EPIStacks:
    """Edge-padded cross-view stacks of one light field in gather layout.

    Attributes:
        rows: (H, V, W + 2*margin, C) centre-row views (left view first),
            padded along x by edge replication.
        cols: (W, V, H + 2*margin, C) centre-column views (top view first),
            spatially transposed and padded along y.
        margin: padding on each side (14 for 29-pixel patches).
        input_y_order: view order :func:`cut_patch_pairs` gives ``input_y``
            ("top-first" or "bottom-first"); ``cols`` is always stored top first.
    Values are grey levels (uint8, or float in [0, 255] for refocused views).
    """

    rows: np.ndarray
    cols: np.ndarray
    margin: int
    input_y_order: str = TRAINING_ORDER

    def __post_init__(self):
        check_input_y_order(self.input_y_order, "EPIStacks.input_y_order")

    @property
    def shape(self) -> tuple[int, int]:
        """Spatial size (H, W) of the centre view."""
        return self.rows.shape[0], self.cols.shape[0]

    @property
    def n_views(self) -> int:
        return self.rows.shape[1]


def make_stacks(row_views: np.ndarray, col_views: np.ndarray, margin: int,
                input_y_order: str = TRAINING_ORDER) -> EPIStacks:
    """Build :class:`EPIStacks` from (V, H, W, C) row and column view stacks.

    Args:
        row_views: (V, H, W, C), centre-row views left to right.
        col_views: (V, H, W, C), centre-column views top to bottom.
        margin: patch half width (``PatchConfig.margin``).
        input_y_order: view order of the vertical patches cut from the stacks.

    Returns:
        :class:`EPIStacks` (same dtype as the input).
    """
    row_views = np.asarray(row_views)
    col_views = np.asarray(col_views)
    if row_views.ndim != 4 or row_views.shape != col_views.shape:
        raise ValueError(
            f"row and column stacks must both be (V, H, W, C); got {row_views.shape} and "
            f"{col_views.shape}"
        )
    rows = np.ascontiguousarray(row_views.transpose(1, 0, 2, 3))           # (H, V, W, C)
    cols = np.ascontiguousarray(col_views.transpose(2, 0, 1, 3))           # (W, V, H, C)
    pad = ((0, 0), (0, 0), (margin, margin), (0, 0))
    return EPIStacks(rows=np.pad(rows, pad, mode="edge"), cols=np.pad(cols, pad, mode="edge"),
                     margin=margin, input_y_order=input_y_order)


def stacks_from_light_field(lf, patch: PatchConfig = PatchConfig()) -> EPIStacks:
    """:func:`make_stacks` for a :class:`~epi_orm_keras.lightfield.LightField`, with the
    patch geometry and ``input_y`` order of ``patch``."""
    if lf.grid != patch.n_views:
        raise ValueError(f"{lf.name}: light field has {lf.grid} views per axis, patch expects "
                         f"{patch.n_views}")
    return make_stacks(lf.row_stack(), lf.col_stack(), patch.margin, patch.input_y_order)


def cut_patch_pairs(stacks: EPIStacks, ys, xs):
    """Cut horizontal and vertical EPI patches centred on pixels (ys, xs).

    Vectorised: one gather per stack, no loop over pixels.

    Args:
        stacks: :class:`EPIStacks` of the light field (or of a refocused copy).
        ys, xs: int arrays (N,) of centre-pixel rows and columns,
            0 <= ys < H, 0 <= xs < W (border pixels use the edge padding).

    Returns:
        (input_x, input_y): float32 arrays (N, V, 2*margin + 1, C), values in
        [0, 1]; ``input_y``'s view axis in ``stacks.input_y_order`` (see the
        module docstring).
    """
    ys = np.asarray(ys, dtype=np.intp).reshape(-1)
    xs = np.asarray(xs, dtype=np.intp).reshape(-1)
    height, width = stacks.shape
    if ys.shape != xs.shape:
        raise ValueError(f"ys and xs differ in length: {ys.shape} vs {xs.shape}")
    if ys.size and (ys.min() < 0 or ys.max() >= height or xs.min() < 0 or xs.max() >= width):
        raise ValueError(
            f"centre pixels out of range: y in [{ys.min()}, {ys.max()}], x in [{xs.min()}, "
            f"{xs.max()}] for a {height}x{width} view"
        )
    span = np.arange(2 * stacks.margin + 1, dtype=np.intp)
    views = np.arange(stacks.n_views, dtype=np.intp)[None, :, None]
    # Reversing the gather index, not the result, keeps bottom-first free of a copy.
    views_y = views[:, ::-1] if stacks.input_y_order == "bottom-first" else views
    # Padded offset m cancels the -m of the window start: window = x + span.
    px = stacks.rows[ys[:, None, None], views, xs[:, None, None] + span[None, None, :]]
    py = stacks.cols[xs[:, None, None], views_y, ys[:, None, None] + span[None, None, :]]
    return _normalise(px), _normalise(py)


def _normalise(patch: np.ndarray) -> np.ndarray:
    """Grey levels -> float32 in [0, 1]: times float32(1/255) in float32, as the
    original computes ``np.float32((1/255) * patch)`` on float32 patches (a
    division by 255 differs in the last bit for about half the values), then clipped."""
    out = np.empty(patch.shape, dtype=np.float32)
    np.multiply(patch, INV_GREY_LEVELS, out=out, casting="unsafe", dtype=np.float32)
    if patch.dtype != np.uint8:  # uint8 * (1/255) is already inside [0, 1]
        np.clip(out, 0.0, 1.0, out=out)
    return out


def iter_pixel_chunks(shape, chunk_size: int, region=None):
    """Pixel coordinates of a map in row-major chunks.

    Args:
        shape: (H, W).
        chunk_size: pixels per chunk (> 0).
        region: optional (y0, y1, x0, x1) half-open box; default the whole map.

    Yields:
        (ys, xs) int arrays of at most ``chunk_size`` pixels, row-major.
    """
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    y0, y1, x0, x1 = region if region is not None else (0, shape[0], 0, shape[1])
    width = x1 - x0
    total = (y1 - y0) * width
    for start in range(0, total, chunk_size):
        flat = np.arange(start, min(start + chunk_size, total), dtype=np.intp)
        yield y0 + flat // width, x0 + flat % width


def iter_patch_pairs(stacks: EPIStacks, chunk_size: int = 4096, region=None):
    """All patch pairs of a scene in chunks; never holds more than one chunk.

    Args:
        stacks: :class:`EPIStacks`.
        chunk_size: pixels per chunk.
        region: optional (y0, y1, x0, x1); default every pixel.

    Yields:
        (ys, xs, input_x, input_y) with the patches as in :func:`cut_patch_pairs`.
    """
    for ys, xs in iter_pixel_chunks(stacks.shape, chunk_size, region):
        px, py = cut_patch_pairs(stacks, ys, xs)
        yield ys, xs, px, py
