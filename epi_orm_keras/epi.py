"""EPI patch pairs as the original cuts them (paper Sec. 3.1).

For a centre pixel (y, x): ``input_x`` = row views[:, y, x-14:x+15] and
``input_y`` = column views[:, y-14:y+15, x], each (9, 29, 3), in [0, 1];
``input_y``'s view order is the weights' (:data:`config.INPUT_Y_ORDERS`).
Stacks are stored edge-padded in a gather layout so that a batch is one
fancy-indexing gather and border pixels have patches too.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .config import PatchConfig, check_input_y_order

GREY_LEVELS = 255.0
INV_GREY_LEVELS = np.float32(1.0 / GREY_LEVELS)


@dataclasses.dataclass(frozen=True)
class EPIStacks:
    """Edge-padded cross-view stacks of one light field, in grey levels.

    Attributes:
        rows: (H, V, W + 2 * margin, C) centre-row views, left view first.
        cols: (W, V, H + 2 * margin, C) centre-column views, top view first,
            spatially transposed.
        margin: padding on each side (14 for 29-pixel patches).
        input_y_order: the view order :func:`cut_patch_pairs` gives ``input_y``.
    """

    rows: np.ndarray
    cols: np.ndarray
    margin: int
    input_y_order: str

    def __post_init__(self):
        check_input_y_order(self.input_y_order, "EPIStacks.input_y_order")

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the centre view."""
        return self.rows.shape[0], self.cols.shape[0]

    @property
    def n_views(self) -> int:
        return self.rows.shape[1]


def gather_layout(row_views: np.ndarray, col_views: np.ndarray, margin: int):
    """(rows, cols) of :class:`EPIStacks` from (V, H, W, C) row and column views.

    Raises:
        ValueError: the two stacks are not both (V, H, W, C) of one shape.
    """
    row_views, col_views = np.asarray(row_views), np.asarray(col_views)
    if row_views.ndim != 4 or row_views.shape != col_views.shape:
        raise ValueError(f"row and column stacks must both be (V, H, W, C); got "
                         f"{row_views.shape} and {col_views.shape}")
    pad = ((0, 0), (0, 0), (margin, margin), (0, 0))
    rows = np.pad(row_views.transpose(1, 0, 2, 3), pad, mode="edge")       # (H, V, W + 2m, C)
    cols = np.pad(col_views.transpose(2, 0, 1, 3), pad, mode="edge")       # (W, V, H + 2m, C)
    return rows, cols


def make_stacks(row_views: np.ndarray, col_views: np.ndarray, margin: int,
                input_y_order: str) -> EPIStacks:
    """:class:`EPIStacks` from (V, H, W, C) row and column views (:func:`gather_layout`)."""
    return EPIStacks(*gather_layout(row_views, col_views, margin), margin, input_y_order)


def stacks_from_light_field(lf, patch: PatchConfig) -> EPIStacks:
    """:func:`make_stacks` of a :class:`~epi_orm_keras.lightfield.LightField` for
    the weights' patch geometry and view order (``ModelConfig.patch``)."""
    if lf.grid != patch.n_views:
        raise ValueError(f"{lf.name}: light field has {lf.grid} views per axis, patch expects "
                         f"{patch.n_views}")
    return make_stacks(lf.row_stack(), lf.col_stack(), patch.margin, patch.input_y_order)


def cut_patch_pairs(stacks: EPIStacks, ys, xs):
    """Patch pairs centred on pixels (ys, xs), one gather per stack.

    Args:
        stacks: :class:`EPIStacks`.
        ys, xs: int (N,) centre rows and columns inside the view.

    Returns:
        (input_x, input_y): float32 (N, V, 2 * margin + 1, C) in [0, 1].

    Raises:
        ValueError: ``ys`` and ``xs`` differ in length or leave the view.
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
    """Grey levels to float32 in [0, 1] by the original's ``np.float32((1/255) * patch)``
    (a division by 255 differs in the last bit for about half the values)."""
    out = np.empty(patch.shape, dtype=np.float32)
    np.multiply(patch, INV_GREY_LEVELS, out=out, casting="unsafe", dtype=np.float32)
    if patch.dtype != np.uint8:  # uint8 * (1/255) is already inside [0, 1]
        np.clip(out, 0.0, 1.0, out=out)
    return out


def iter_pixel_chunks(shape, chunk_size: int, region=None):
    """(ys, xs) of at most ``chunk_size`` pixels each, row-major over ``shape``
    (H, W) or the half-open box ``region`` (y0, y1, x0, x1)."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    y0, y1, x0, x1 = region if region is not None else (0, shape[0], 0, shape[1])
    width = x1 - x0
    total = (y1 - y0) * width
    for start in range(0, total, chunk_size):
        flat = np.arange(start, min(start + chunk_size, total), dtype=np.intp)
        yield y0 + flat // width, x0 + flat % width


def iter_patch_pairs(stacks: EPIStacks, chunk_size: int = 4096, region=None):
    """(ys, xs, input_x, input_y) per chunk of :func:`iter_pixel_chunks`, one
    chunk in memory at a time."""
    for ys, xs in iter_pixel_chunks(stacks.shape, chunk_size, region):
        px, py = cut_patch_pairs(stacks, ys, xs)
        yield ys, xs, px, py
