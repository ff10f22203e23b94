"""Render training light fields with Blender (Cycles) in the HCI benchmark's layout.

Runs in its own environment (``bpy`` pins Python 3.11 and numpy < 2; see
EXPERIMENTS.md "Rendered training scenes"):

    python experiments/rendered_scenes/render/render_lightfields.py --out renders --scenes 60 --seed 0

Each scene ``<out>/render_<seed>/`` holds what an HCI scene folder holds:
``input_CamNNN.png`` for the 17 cross views (``--all-views``: all 81),
``gt_disp_lowres.pfm`` (the centre view's disparity) and ``parameters.cfg``
(the rig, ``disp_min``/``disp_max``, category ``rendered``), so
``train.py --render-dirs <out>`` trains on them like any scene with GT.

The rig is the benchmark's (Honauer et al., ACCV 2016): a 9x9 grid of
parallel cameras, focal length 100 mm, 35 mm sensor, sensors shifted so that
the focus plane at 4.25 m has zero disparity; the baseline is 25 mm at 512 px
and scales with 512 / size so that disparities in pixels do not depend on the
resolution. View (r, c) sits at x = (c - 4) b, y = (4 - r) b (rows go
down), which gives the benchmark's convention ``view(r, c)(y - d (r-4),
x - d (c-4)) = centre(y, x)``, near points having positive disparity. The GT comes from the depth along the optical axis of the
centre camera, found by casting one ray through each pixel's centre against
the scene's geometry (no pixel filter, so no pixel's GT is a blend of two
surfaces), with the benchmark's formula
(:func:`disparity_from_depth`).

Scenes are a seeded draw (:func:`sample_scene`, numpy only): a tilted
background card, then curved (spheres, tori, cylinders, cones, Suzanne),
slanted (cards, boxes) and thin (rods) objects at disparities across the
range, occluding each other; materials from matte to glossy and metallic,
textured procedurally or with crops of the centre views of the benchmark's
no-GT training scenes (``--texture-dir``; test scenes refused); a sun with
soft shadows and a grey sky. A seed gives the same scene.

Each scene is rendered into ``<out>/.render_<seed>.tmp`` and renamed into
place when complete; a rerun skips finished scenes and redoes unfinished ones.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from epi_orm_keras import formats, hci, lightfield

CATEGORY = "rendered"
"""``category`` in the rendered scenes' parameters.cfg."""

TEXTURE_SCENES = ("greek", "kitchen", "rosemary", "vinyl")
"""No-GT training scenes whose centre views texture rendered objects by default."""


def _rig_scale(params: formats.SceneParameters, where: str) -> tuple[float, float]:
    needed = ("baseline_mm", "focal_length_mm", "sensor_size_mm", "image_resolution_x_px",
              "focus_distance_m")
    missing = [name for name in needed if getattr(params, name) is None]
    if missing:
        raise formats.LightFieldError(f"{where}: parameters lack {', '.join(missing)}")
    scale = (params.baseline_mm * params.focal_length_mm * params.image_resolution_x_px
             / (params.sensor_size_mm * 1000.0))
    return scale, 1.0 / params.focus_distance_m


def disparity_from_depth(depth_m: np.ndarray, params: formats.SceneParameters) -> np.ndarray:
    """The benchmark's disparity (pixels between adjacent views) of a depth
    along the optical axis: ``d = b f R / s (1/Z - 1/Z_focus)`` (baseline b,
    focal length f, sensor size s in mm, R pixels across, Z in mm), positive
    in front of the focus plane.

    Args:
        depth_m: depth in metres, any shape.
        params: the rig (baseline, focal length, sensor, resolution, focus distance).

    Returns:
        disparity, same shape (float64 for float64 input).

    Raises:
        formats.LightFieldError: a rig value is missing.
    """
    scale, inv_focus = _rig_scale(params, "disparity_from_depth")
    return scale * (1.0 / np.asarray(depth_m) - inv_focus)


def depth_from_disparity(disparity: np.ndarray, params: formats.SceneParameters) -> np.ndarray:
    """Inverse of :func:`disparity_from_depth`: depth in metres."""
    scale, inv_focus = _rig_scale(params, "depth_from_disparity")
    return 1.0 / (np.asarray(disparity) / scale + inv_focus)


def write_parameters(path, params: formats.SceneParameters, meta: dict) -> None:
    """Write an HCI-style parameters.cfg ([intrinsics], [extrinsics], [meta]),
    atomically; ``meta`` adds lines to [meta]. :func:`read_parameters` reads it back."""
    p = params
    lines = ["[intrinsics]", f"focal_length_mm = {p.focal_length_mm}",
             f"image_resolution_x_px = {p.image_resolution_x_px}",
             f"image_resolution_y_px = {p.image_resolution_y_px}",
             f"sensor_size_mm = {p.sensor_size_mm}", f"fstop = {p.fstop}", "",
             "[extrinsics]", f"num_cams_x = {p.num_cams_x}", f"num_cams_y = {p.num_cams_y}",
             f"baseline_mm = {p.baseline_mm}", f"focus_distance_m = {p.focus_distance_m}",
             "center_cam_x_m = 0.0", "center_cam_y_m = 0.0", "center_cam_z_m = 0.0",
             "center_cam_rx_rad = 0.0", "center_cam_ry_rad = 0.0", "center_cam_rz_rad = 0.0", "",
             "[meta]", f"category = {p.category}", f"disp_min = {p.disp_min}",
             f"disp_max = {p.disp_max}"] + [f"{k} = {v}" for k, v in meta.items()]
    formats.write_atomic(path, ("\n".join(lines) + "\n").encode())


@dataclasses.dataclass(frozen=True)
class RigConfig:
    """The camera rig and the disparity range the scene is built for.

    Attributes:
        size: image width and height in pixels.
        grid: views per side (9).
        focal_length_mm, sensor_size_mm: the benchmark's 100 mm and 35 mm.
        focus_distance_m: depth of zero disparity (4.25 m as in the benchmark).
        baseline_512_mm: baseline at 512 px (25 mm); scaled by 512 / size.
        disp_min, disp_max: disparities (pixels) the objects are placed within.
    """

    size: int = 512
    grid: int = hci.GRID
    focal_length_mm: float = 100.0
    sensor_size_mm: float = 35.0
    focus_distance_m: float = 4.25
    baseline_512_mm: float = 25.0
    disp_min: float = -1.5
    disp_max: float = 1.5

    @property
    def baseline_mm(self) -> float:
        return self.baseline_512_mm * 512 / self.size

    def params(self, disp_min: float, disp_max: float) -> formats.SceneParameters:
        """The rig as :class:`SceneParameters` (``disp_min``/``disp_max`` given)."""
        return formats.SceneParameters(
            category=CATEGORY, focal_length_mm=self.focal_length_mm,
            sensor_size_mm=self.sensor_size_mm, fstop=100.0, image_resolution_x_px=self.size,
            image_resolution_y_px=self.size, num_cams_x=self.grid, num_cams_y=self.grid,
            baseline_mm=self.baseline_mm, focus_distance_m=self.focus_distance_m,
            disp_min=disp_min, disp_max=disp_max)

    def depth_for_disparity(self, disparity):
        """Depth (m) along the optical axis at which a point has ``disparity`` (px)."""
        return depth_from_disparity(np.asarray(disparity, np.float64),
                                               self.params(self.disp_min, self.disp_max))

    def camera(self, row: int, col: int) -> tuple[float, float, float, float]:
        """Position (x, y in m; z = 0, looking down -z) and sensor shift
        (Blender's ``shift_x``/``shift_y``, in sensor widths) of view (row, col).

        The shift moves the image by what the offset moves a point on the focus
        plane, so that plane has zero disparity in every view.
        """
        centre = self.grid // 2
        x = (col - centre) * self.baseline_mm / 1000
        y = -(row - centre) * self.baseline_mm / 1000
        scale = self.focal_length_mm / (self.focus_distance_m * self.sensor_size_mm)
        return x, y, -x * scale, -y * scale

    def half_width(self, depth_m: float) -> float:
        """Half the width (m) the centre camera sees at ``depth_m``."""
        return depth_m * self.sensor_size_mm / (2 * self.focal_length_mm)


# ------------------------------------------------------------------ the scene draw (numpy only)

SHAPES = ("sphere", "torus", "cylinder", "cone", "monkey", "card", "box", "rod")


def sample_scene(seed: int, rig: RigConfig, n_textures: int) -> dict:
    """A scene description drawn from ``seed`` (JSON-serialisable).

    Args:
        seed: the scene's seed.
        rig: the rig the objects are placed in front of.
        n_textures: how many texture images are available (0: procedural only).

    Returns:
        ``{"seed", "objects": [...], "sun": {...}, "sky": float}``; each object
        has ``shape``, ``location`` (m), ``rotation`` (rad), ``scale`` (m) and
        ``material`` (``kind`` "image"/"noise"/"voronoi"/"checker"/"wave",
        colours, roughness, metallic, texture index and mapping).
    """
    rng = np.random.default_rng([2024, seed])
    objects = []
    far = float(rig.depth_for_disparity(rig.disp_min + 0.15))
    tilt = rng.uniform(-0.25, 0.25, 2)
    half = rig.half_width(far) + rig.grid * rig.baseline_mm / 1000
    objects.append(dict(shape="card", location=[0.0, 0.0, -far],
                        rotation=[float(tilt[0]), float(tilt[1]), float(rng.uniform(0, np.pi))],
                        scale=[3 * half, 3 * half, 1.0], material=_material(rng, n_textures, half / 4)))
    for _ in range(int(rng.integers(12, 26))):
        shape = str(rng.choice(SHAPES))
        disparity = rng.uniform(rig.disp_min + 0.5, rig.disp_max - 0.15)
        depth = float(rig.depth_for_disparity(disparity))
        u, v = rng.uniform(-0.85, 0.85, 2) * rig.half_width(depth)
        size = rng.uniform(0.1, 0.45) * 2 * rig.half_width(depth)
        if shape == "rod":                      # thin: 1-4 px wide, long
            width = rng.uniform(1, 4) * 2 * rig.half_width(depth) / rig.size
            scale = [width, width, size * rng.uniform(1.5, 3)]
        elif shape == "card":                   # slanted planes
            scale = [size, size * rng.uniform(0.4, 1.0), 1.0]
        else:
            scale = list(size * rng.uniform(0.5, 1.0, 3)) if shape == "box" else [size] * 3
        rotation = rng.uniform(-np.pi, np.pi, 3)
        if shape == "card":
            rotation[:2] = rng.uniform(-1.1, 1.1, 2)
        objects.append(dict(shape=shape, location=[float(u), float(v), -depth],
                            rotation=[float(a) for a in rotation], scale=[float(s) for s in scale],
                            material=_material(rng, n_textures, size)))
    sun = dict(elevation=float(rng.uniform(0.5, 1.3)), azimuth=float(rng.uniform(0, 2 * np.pi)),
               strength=float(rng.uniform(2.5, 4.5)), angle=float(rng.uniform(0.01, 0.1)))
    return dict(seed=seed, objects=objects, sun=sun, sky=float(rng.uniform(0.15, 0.5)))


def _material(rng, n_textures: int, size: float) -> dict:
    kinds = ["noise", "voronoi", "checker", "wave"] + (["image"] * 4 if n_textures else [])
    return dict(kind=str(rng.choice(kinds)),
                colours=[[float(c) for c in rng.uniform(0.03, 0.95, 3)] for _ in range(3)],
                roughness=float(rng.choice([rng.uniform(0.05, 0.25), rng.uniform(0.3, 0.95)])),
                metallic=float(rng.uniform(0.3, 0.9) if rng.random() < 0.15 else 0.0),
                texture=int(rng.integers(n_textures)) if n_textures else -1,
                mapping=dict(scale=float(rng.uniform(0.4, 3.0) / size),
                             offset=[float(o) for o in rng.uniform(0, 1, 3)],
                             angle=float(rng.uniform(0, np.pi))))


# ------------------------------------------------------------------ Blender

def _bpy():
    try:
        import bpy
    except ImportError:
        raise SystemExit("error: this script needs Blender's Python module (bpy); set up its "
                         "environment as EXPERIMENTS.md 'Rendered training scenes' says") from None
    return bpy


def build_scene(spec: dict, rig: RigConfig, textures: list, samples: int, denoise: bool):
    """Build ``spec`` in an empty Blender scene; returns (scene, camera, objects)."""
    bpy = _bpy()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = denoise
    scene.cycles.seed = spec["seed"]
    scene.render.resolution_x = scene.render.resolution_y = rig.size
    scene.render.resolution_percentage = 100
    scene.render.use_persistent_data = True     # the BVH is built once for all views
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.render.image_settings.color_depth = "8"
    scene.view_settings.view_transform = "Standard"
    images = [bpy.data.images.load(str(p)) for p in textures]

    world = bpy.data.worlds.new("sky")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (*[spec["sky"]] * 3, 1)
    scene.world = world
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", type="SUN"))
    sun.data.energy = spec["sun"]["strength"]
    sun.data.angle = spec["sun"]["angle"]
    sun.rotation_euler = (math.pi / 2 - spec["sun"]["elevation"], 0.0, spec["sun"]["azimuth"])
    scene.collection.objects.link(sun)

    objects = []
    for k, item in enumerate(spec["objects"]):
        obj = _add_shape(bpy, item["shape"])
        obj.name = f"obj{k:02d}_{item['shape']}"
        obj.location = item["location"]
        obj.rotation_euler = item["rotation"]
        obj.scale = item["scale"]
        obj.data.materials.append(_make_material(bpy, item["material"], images, obj.name))
        objects.append(obj)

    camera = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    camera.data.lens = rig.focal_length_mm
    camera.data.sensor_fit = "HORIZONTAL"
    camera.data.sensor_width = rig.sensor_size_mm
    camera.data.clip_start = 0.05
    camera.data.clip_end = 100.0
    scene.collection.objects.link(camera)
    scene.camera = camera
    return scene, camera, objects


def _add_shape(bpy, shape: str):
    ops = bpy.ops.mesh
    if shape == "sphere":
        ops.primitive_uv_sphere_add(segments=64, ring_count=32, radius=0.5)
    elif shape == "torus":
        ops.primitive_torus_add(major_radius=0.35, minor_radius=0.12, major_segments=64,
                                minor_segments=24)
    elif shape in ("cylinder", "rod"):
        ops.primitive_cylinder_add(vertices=48, radius=0.5, depth=1.0)
    elif shape == "cone":
        ops.primitive_cone_add(vertices=48, radius1=0.5, depth=1.0)
    elif shape == "monkey":
        ops.primitive_monkey_add(size=1.0)
        bpy.context.object.modifiers.new("smooth", "SUBSURF").levels = 2
    elif shape == "card":
        ops.primitive_plane_add(size=1.0)
    elif shape == "box":
        ops.primitive_cube_add(size=1.0)
    else:
        raise ValueError(f"unknown shape {shape!r}; known: {SHAPES}")
    obj = bpy.context.object
    if shape in ("sphere", "torus", "monkey", "cylinder", "cone", "rod"):
        bpy.ops.object.shade_smooth()
    return obj


def _make_material(bpy, spec: dict, images: list, name: str):
    material = bpy.data.materials.new(name)
    material.use_nodes = True
    nodes, links = material.node_tree.nodes, material.node_tree.links
    bsdf = nodes["Principled BSDF"]
    bsdf.inputs["Roughness"].default_value = spec["roughness"]
    bsdf.inputs["Metallic"].default_value = spec["metallic"]
    coords = nodes.new("ShaderNodeTexCoord")
    mapping = nodes.new("ShaderNodeMapping")
    m = spec["mapping"]
    mapping.inputs["Scale"].default_value = [m["scale"]] * 3
    mapping.inputs["Location"].default_value = m["offset"]
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, m["angle"])
    kind = spec["kind"]
    links.new(coords.outputs["UV" if kind == "image" else "Object"], mapping.inputs["Vector"])
    if kind == "image":
        tex = nodes.new("ShaderNodeTexImage")
        tex.image = images[spec["texture"]]
        tex.extension = "MIRROR"
        mapping.inputs["Scale"].default_value = [min(m["scale"] * 0.1, 1.5)] * 3
        colour = tex.outputs["Color"]
    elif kind == "checker":
        tex = nodes.new("ShaderNodeTexChecker")
        tex.inputs["Color1"].default_value = (*spec["colours"][0], 1)
        tex.inputs["Color2"].default_value = (*spec["colours"][1], 1)
        tex.inputs["Scale"].default_value = 4.0
        colour = tex.outputs["Color"]
    else:
        tex = nodes.new({"noise": "ShaderNodeTexNoise", "voronoi": "ShaderNodeTexVoronoi",
                         "wave": "ShaderNodeTexWave"}[kind])
        tex.inputs["Scale"].default_value = 6.0
        if kind == "noise":
            tex.inputs["Detail"].default_value = 8.0       # fine structure down to pixels
        ramp = nodes.new("ShaderNodeValToRGB")
        elements = ramp.color_ramp.elements
        elements[0].color = (*spec["colours"][0], 1)
        elements[1].color = (*spec["colours"][1], 1)
        elements.new(0.5).color = (*spec["colours"][2], 1)
        links.new(tex.outputs["Distance" if kind == "voronoi" else "Fac"], ramp.inputs["Fac"])
        colour = ramp.outputs["Color"]
    links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
    links.new(colour, bsdf.inputs["Base Color"])
    return material


def ray_cast_depth(scene, rig: RigConfig, objects: list) -> tuple[np.ndarray, np.ndarray]:
    """Depth along the centre camera's optical axis through each pixel centre.

    Returns:
        depth (H, W) float64 in m (inf where no surface), and the index into
        ``objects`` of the surface hit (H, W) int (-1: none).
    """
    from mathutils import Vector

    depsgraph = scene.view_layers[0].depsgraph
    depsgraph.update()
    index = {obj.name: k for k, obj in enumerate(objects)}
    pitch = rig.sensor_size_mm / rig.size / rig.focal_length_mm
    depth = np.full((rig.size, rig.size), np.inf)
    hit = np.full((rig.size, rig.size), -1, np.int64)
    origin = Vector((0.0, 0.0, 0.0))
    half = rig.size / 2
    for i in range(rig.size):
        dy = (half - i - 0.5) * pitch
        for j in range(rig.size):
            found, location, _, _, obj, _ = scene.ray_cast(
                depsgraph, origin, Vector(((j + 0.5 - half) * pitch, dy, -1.0)))
            if found:
                depth[i, j] = -location.z
                hit[i, j] = index.get(obj.original.name if obj.original else obj.name, -1)
    return depth, hit


def render_view(scene, camera, rig: RigConfig, row: int, col: int, path: Path) -> None:
    x, y, shift_x, shift_y = rig.camera(row, col)
    camera.location = (x, y, 0.0)
    camera.data.shift_x, camera.data.shift_y = shift_x, shift_y
    scene.render.filepath = str(path)
    _bpy().ops.render.render(write_still=True)


def render_ids(scene, camera, rig: RigConfig, objects: list, path: Path) -> list:
    """Render the centre view with one flat grey level per object, one
    sample at the pixel centre and no filter: the check that the ray-cast GT
    and Cycles' pixels agree (:func:`decode_ids`). Returns the grey levels."""
    bpy = _bpy()
    levels = [(k + 1) / (len(objects) + 1) for k in range(len(objects))]
    for obj, level in zip(objects, levels):
        material = bpy.data.materials.new(f"id_{obj.name}")
        material.use_nodes = True
        nodes = material.node_tree.nodes
        nodes.remove(nodes["Principled BSDF"])
        emission = nodes.new("ShaderNodeEmission")
        emission.inputs["Color"].default_value = (level, level, level, 1)
        material.node_tree.links.new(emission.outputs["Emission"],
                                     nodes["Material Output"].inputs["Surface"])
        obj.data.materials[0] = material
    scene.world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
    scene.cycles.samples = 1
    scene.cycles.use_denoising = False
    scene.cycles.filter_width = 0.01
    render_view(scene, camera, rig, rig.grid // 2, rig.grid // 2, path)
    return levels


def decode_ids(image: np.ndarray, levels: list) -> np.ndarray:
    """Object index per pixel of a :func:`render_ids` image (uint8 RGB, sRGB
    encoded): the nearest grey level."""
    linear = image[..., 0].astype(np.float64) / 255
    linear = np.where(linear <= 0.04045, linear / 12.92, ((linear + 0.055) / 1.055) ** 2.4)
    return np.abs(linear[..., None] - np.asarray(levels)).argmin(-1)


# ------------------------------------------------------------------ one scene, atomically

def texture_images(texture_dir, names=TEXTURE_SCENES) -> list:
    """Centre views of the named no-GT scenes under ``texture_dir`` (test scenes refused)."""
    if texture_dir is None:
        return []
    paths = []
    for name in names:
        try:
            hci.check_source_scene(name, "texture scene")
        except hci.HeldOutSceneError as exc:
            raise SystemExit(f"error: {exc}") from None
        scene = lightfield.find_scene(name, texture_dir)
        paths.append(scene / lightfield.view_file_name(hci.CENTRE_VIEW, hci.CENTRE_VIEW))
    return paths


def render_scene(seed: int, out: Path, rig: RigConfig, textures: list, samples: int,
                 denoise: bool, all_views: bool = False, check_ids: bool = False, log=print) -> Path:
    """Render one scene into ``out/render_<seed>`` (skipped if complete).

    Returns:
        the scene folder.
    """
    name = f"render_{seed:06d}"
    final = out / name
    if final.is_dir():
        return final
    tmp = out / f".{name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)       # an interrupted earlier attempt
    tmp.mkdir(parents=True)
    start = time.monotonic()
    spec = sample_scene(seed, rig, len(textures))
    scene, camera, objects = build_scene(spec, rig, textures, samples, denoise)
    depth, hit = ray_cast_depth(scene, rig, objects)
    if not np.isfinite(depth).all():
        raise RuntimeError(f"{name}: {int((~np.isfinite(depth)).sum())} pixels see no surface")
    params = rig.params(0.0, 0.0)
    disparity = disparity_from_depth(depth, params).astype(np.float32)
    formats.write_pfm(tmp / hci.GT_FILE, disparity)
    views = lightfield.all_views(rig.grid) if all_views else list(dict.fromkeys(
        lightfield.cross_views(rig.grid)))
    for k, (row, col) in enumerate(views):
        render_view(scene, camera, rig, row, col, tmp / lightfield.view_file_name(row, col, rig.grid))
        log(f"{name}: view {k + 1}/{len(views)} ({time.monotonic() - start:.0f} s)")
    disp_min = math.floor(float(disparity.min()) * 10) / 10
    disp_max = math.ceil(float(disparity.max()) * 10) / 10
    write_parameters(tmp / hci.CFG_FILE, rig.params(disp_min, disp_max),
                             dict(scene=name, seed=seed,
                                  renderer=f"Blender {_bpy().app.version_string} Cycles",
                                  samples=samples, denoise=denoise, objects=len(objects)))
    formats.write_atomic(tmp / "scene.json", json.dumps(spec, indent=1).encode())
    np.save(tmp / "object_index.npy", hit.astype(np.int16))
    if check_ids:
        levels = render_ids(scene, camera, rig, objects, tmp / "ids.png")
        formats.write_atomic(tmp / "ids.json", json.dumps(levels).encode())
    os.replace(tmp, final)
    log(f"{name}: done in {time.monotonic() - start:.0f} s (disparity {disp_min} .. {disp_max})")
    return final


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="folder of the scene folders")
    parser.add_argument("--scenes", type=int, default=1, help="how many scenes")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first scene")
    parser.add_argument("--size", type=int, default=RigConfig.size, help="image size (pixels)")
    parser.add_argument("--samples", type=int, default=16, help="Cycles samples per pixel")
    parser.add_argument("--no-denoise", action="store_true", help="no OpenImageDenoise")
    parser.add_argument("--all-views", action="store_true", help="all 81 views, not the 17 cross views")
    parser.add_argument("--texture-dir", default=None,
                        help="HCI root whose no-GT training scenes' centre views texture objects "
                             "($EPI_ORM_DATA when not given; none found: procedural textures only)")
    parser.add_argument("--check-ids", action="store_true",
                        help="also render ids.png, the centre view with flat object ids (GT check)")
    args = parser.parse_args(argv)
    if args.size < 16 or args.scenes < 1 or args.samples < 1:
        parser.error(f"--size >= 16, --scenes >= 1, --samples >= 1 needed; got {args.size}, "
                     f"{args.scenes}, {args.samples}")
    if args.texture_dir and not Path(args.texture_dir).is_dir():
        print(f"error: --texture-dir {args.texture_dir}: folder not found", file=sys.stderr)
        return 2
    try:
        texture_dir = lightfield.resolve_data_dir(args.texture_dir)
        textures = texture_images(texture_dir) if texture_dir else []
    except formats.LightFieldError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        formats.check_output_dir(args.out, "--out")
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    rig = RigConfig(size=args.size)
    start = time.monotonic()
    for k in range(args.scenes):
        render_scene(args.seed + k, args.out, rig, textures, args.samples, not args.no_denoise,
                     args.all_views, args.check_ids, log=lambda line: print(line, flush=True))
        elapsed = time.monotonic() - start
        print(f"scene {k + 1}/{args.scenes}, {elapsed:.0f} s, about "
              f"{elapsed / (k + 1) * (args.scenes - k - 1):.0f} s left", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
