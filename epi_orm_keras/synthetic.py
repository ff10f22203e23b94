"""Synthetic light fields with exactly known disparity: textured planes
``d(y0, x0) = a + b y0 + c x0`` over centre-view supports in front of a
background plane, the nearest (largest d) visible.

Views are ray cast backwards under the HCI convention (README "Conventions"):
for view pixel (y, x) of view (r, c), ``d = (a + b y + c x) / (1 - b (r-4) -
c (c_-4))`` solves the plane at the centre-view point where its texture is
read. The ``occlusion`` mask marks centre pixels hidden, out of frame, or
within a pixel of another plane in some view.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .hci import GRID
from .formats import SceneParameters
from .lightfield import LightField, all_views, cross_views
from .refocus import sample_bilinear


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Settings of :func:`generate_light_field`: view size, foreground planes,
    the GT's range, the share of slanted planes and their largest disparity
    change across the view, support sizes, "cross" or "all" views, and the
    procedural textures' noise scales (px)."""

    height: int = 512
    width: int = 512
    n_planes: int = 5
    disp_min: float = -3.5
    disp_max: float = 3.5
    slanted_fraction: float = 0.5
    max_slope: float = 1.5
    min_size: int = 60
    max_size: int = 260
    views: str = "cross"
    texture_octaves: tuple = (2, 4, 8, 16, 32, 64)

    def __post_init__(self):
        if self.disp_max <= self.disp_min:
            raise ValueError(f"SyntheticConfig: disp_max {self.disp_max} <= disp_min {self.disp_min}")
        if self.views not in ("cross", "all"):
            raise ValueError(f"SyntheticConfig.views must be 'cross' or 'all', got {self.views!r}")
        if self.n_planes < 0:
            raise ValueError(f"SyntheticConfig.n_planes must be >= 0, got {self.n_planes}")


@dataclasses.dataclass(frozen=True)
class Plane:
    """One plane ``d = a + b y0 + c x0``: its support (``shape`` "all",
    "ellipse" or "rect", centre, half sizes, rotation) and float32 (Ht, Wt, 3)
    ``texture`` read at (y0 scale + oy, x0 scale + ox)."""

    a: float
    b: float
    c: float
    shape: str
    cy: float
    cx: float
    ry: float
    rx: float
    angle: float
    texture: np.ndarray
    tex_scale: float
    tex_oy: float
    tex_ox: float

    def covers(self, y0: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """Bool mask of centre-view positions inside the support."""
        if self.shape == "all":
            return np.ones(np.shape(y0), dtype=bool)
        cos, sin = np.cos(self.angle), np.sin(self.angle)
        u = ((y0 - self.cy) * cos + (x0 - self.cx) * sin) / self.ry
        v = (-(y0 - self.cy) * sin + (x0 - self.cx) * cos) / self.rx
        if self.shape == "ellipse":
            return u * u + v * v <= 1.0
        return (np.abs(u) <= 1.0) & (np.abs(v) <= 1.0)


def procedural_texture(rng: np.random.Generator, height: int, width: int,
                       octaves=(2, 4, 8, 16, 32, 64)) -> np.ndarray:
    """Coloured value noise, float32 (height, width, 3) in [0, 255]; coarser
    octaves weigh more (1/f-like, as natural images)."""
    out = np.zeros((height, width, 3), dtype=np.float32)
    yy, xx = np.meshgrid(np.arange(height, dtype=np.float32), np.arange(width, dtype=np.float32),
                         indexing="ij")
    for cell in octaves:
        grid = rng.random((height // cell + 2, width // cell + 2, 3), dtype=np.float32)
        grid = 0.6 * grid + 0.4 * grid.mean(axis=2, keepdims=True)  # partly grey, partly colour
        out += np.float32(cell ** 0.25) * sample_bilinear(grid, yy / cell, xx / cell)
    out -= out.min()
    out *= rng.uniform(120, 250) / max(float(out.max()), 1e-6)
    out += rng.uniform(0, 255 - float(out.max()))
    return out


def _random_plane(rng, cfg: SyntheticConfig, textures, disp_low: float, background: bool) -> Plane:
    height, width = cfg.height, cfg.width
    # The plane's disparity is a + b*y0 + c*x0 with |b|*H + |c|*W <= slope; keep
    # it inside [disp_low, disp_max] over the whole frame (shifted views included).
    slope = 0.0
    if rng.random() < cfg.slanted_fraction:
        slope = rng.uniform(0.2, cfg.max_slope)
    direction = rng.uniform(0, 2 * np.pi)
    b = slope * np.sin(direction) / height
    c = slope * np.cos(direction) / width
    span = 0.5 * (abs(b) * height + abs(c) * width)
    low, high = disp_low + span, cfg.disp_max - span
    centre_disp = rng.uniform(low, max(low, high))
    a = centre_disp - b * height / 2 - c * width / 2
    if background:
        shape, cy, cx, ry, rx, angle = "all", 0.0, 0.0, 1.0, 1.0, 0.0
    else:
        shape = "ellipse" if rng.random() < 0.5 else "rect"
        ry = rng.uniform(cfg.min_size, cfg.max_size) / 2
        rx = rng.uniform(cfg.min_size, cfg.max_size) / 2
        cy = rng.uniform(0, height)
        cx = rng.uniform(0, width)
        angle = rng.uniform(0, np.pi)
    if textures:
        texture = np.asarray(textures[rng.integers(len(textures))], dtype=np.float32)
    else:
        texture = procedural_texture(rng, height, width, cfg.texture_octaves)
    scale = rng.uniform(0.6, 1.0)
    t_h, t_w = texture.shape[:2]
    tex_oy = rng.uniform(0, max(t_h - scale * height, 0))
    tex_ox = rng.uniform(0, max(t_w - scale * width, 0))
    return Plane(a=float(a), b=float(b), c=float(c), shape=shape, cy=cy, cx=cx, ry=ry, rx=rx,
                 angle=angle, texture=texture, tex_scale=scale, tex_oy=tex_oy, tex_ox=tex_ox)


def random_planes(rng: np.random.Generator, cfg: SyntheticConfig, textures=None) -> list:
    """A background plane (low in the range, so mostly behind) and ``cfg.n_planes`` foreground planes."""
    split = cfg.disp_min + 0.35 * (cfg.disp_max - cfg.disp_min)
    bg_cfg = dataclasses.replace(cfg, disp_max=split)
    planes = [_random_plane(rng, bg_cfg, textures, cfg.disp_min, background=True)]
    planes += [_random_plane(rng, cfg, textures, cfg.disp_min, background=False)
               for _ in range(cfg.n_planes)]
    return planes


def _cast(planes, ys, xs, dr: int, dc: int):
    """Visible plane id and disparity at view positions (ys, xs) of view offset (dr, dc)."""
    best_d = np.full(np.shape(ys), -np.inf, dtype=np.float64)
    best_id = np.full(np.shape(ys), -1, dtype=np.int32)
    best_y0 = np.zeros(np.shape(ys))
    best_x0 = np.zeros(np.shape(ys))
    for k, plane in enumerate(planes):
        d = (plane.a + plane.b * ys + plane.c * xs) / (1.0 - plane.b * dr - plane.c * dc)
        y0 = ys + d * dr
        x0 = xs + d * dc
        win = plane.covers(y0, x0) & (d > best_d)
        best_d = np.where(win, d, best_d)
        best_id = np.where(win, k, best_id)
        best_y0 = np.where(win, y0, best_y0)
        best_x0 = np.where(win, x0, best_x0)
    return best_id, best_d, best_y0, best_x0


def render_view(planes, height: int, width: int, dr: int, dc: int):
    """Render one view at angular offset (dr, dc) from the centre.

    Returns:
        (image uint8 (H, W, 3), plane ids int32 (H, W), disparity float64 (H, W)).
    """
    ys, xs = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64),
                         indexing="ij")
    ids, disp, y0, x0 = _cast(planes, ys, xs, dr, dc)
    image = np.zeros((height, width, 3), dtype=np.float32)
    for k, plane in enumerate(planes):
        sel = ids == k
        if sel.any():
            image[sel] = sample_bilinear(plane.texture, y0[sel] * plane.tex_scale + plane.tex_oy,
                                         x0[sel] * plane.tex_scale + plane.tex_ox)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8), ids, disp


def generate_light_field(seed=0, cfg: SyntheticConfig = SyntheticConfig(), textures=None,
                         name: str | None = None) -> LightField:
    """A seeded synthetic :class:`~epi_orm_keras.lightfield.LightField` with
    exact float32 ``gt_disp``, ``masks["occlusion"]`` and the GT's range in
    ``params``; ``textures``: (H, W, 3) images to use instead of procedural ones."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    planes = random_planes(rng, cfg, textures)
    centre = GRID // 2
    keys = list(dict.fromkeys(cross_views() if cfg.views == "cross" else all_views()))
    views, ids = {}, {}
    for r, c in keys:
        views[(r, c)], ids[(r, c)], disp = render_view(planes, cfg.height, cfg.width,
                                                       r - centre, c - centre)
        if (r, c) == (centre, centre):
            gt = disp.astype(np.float32)
    occlusion = _occlusion_mask(ids, gt, centre)
    params = SceneParameters(scene=name, category="synthetic",
                             image_resolution_x_px=cfg.width, image_resolution_y_px=cfg.height,
                             num_cams_x=GRID, num_cams_y=GRID,
                             disp_min=float(gt.min()), disp_max=float(gt.max()))
    label = name or (f"synthetic_{seed}" if not isinstance(seed, np.random.Generator)
                     else "synthetic")
    return LightField(name=label, views=views, gt_disp=gt, params=params,
                      masks={"occlusion": occlusion}, path=None, grid=GRID)


def _occlusion_mask(ids: dict, gt: np.ndarray, centre: int) -> np.ndarray:
    """Centre pixels whose bilinear footprint in some view is not their own plane."""
    height, width = gt.shape
    own = ids[(centre, centre)]
    ys, xs = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    occluded = np.zeros((height, width), dtype=bool)
    for (r, c), view_ids in ids.items():
        if (r, c) == (centre, centre):
            continue
        py = ys - gt * (r - centre)
        px = xs - gt * (c - centre)
        occluded |= (py < 0) | (py > height - 1) | (px < 0) | (px > width - 1)
        y0 = np.clip(np.floor(py).astype(np.intp), 0, height - 1)
        x0 = np.clip(np.floor(px).astype(np.intp), 0, width - 1)
        y1 = np.minimum(y0 + 1, height - 1)
        x1 = np.minimum(x0 + 1, width - 1)
        for yy in (y0, y1):
            for xx in (x0, x1):
                occluded |= view_ids[yy, xx] != own
    return occluded
