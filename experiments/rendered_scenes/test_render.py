"""render/render_lightfields.py (the rendered-scenes study): the rig's formulas (numpy, here) and a tiny
Blender render checked with the project's own readers (in the renderer's
environment: ``$EPI_ORM_RENDER_PYTHON``, else ``.venv-render/bin/python``)."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from tests.oracles import warp_error
import pytest

from epi_orm_keras import formats, lightfield

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = Path(__file__).resolve().parent / "render" / "render_lightfields.py"


def _module():
    spec = importlib.util.spec_from_file_location("render_lightfields", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module          # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _render_python() -> str:
    given = os.environ.get("EPI_ORM_RENDER_PYTHON")
    if given:
        return given                       # named: a broken one fails, it is not skipped
    local = ROOT / ".venv-render" / "bin" / "python"
    if not local.is_file():
        pytest.skip("no renderer environment (experiments/rendered_scenes/NOTES.md)")
    return str(local)


def test_disparity_formula_reproduces_cotton_from_its_depth(data_dir):
    """gt_depth_lowres.pfm through the rig's formula gives gt_disp_lowres.pfm."""
    scene = data_dir / "training" / "cotton"
    depth = formats.read_pfm(scene / "gt_depth_lowres.pfm")
    disparity = formats.read_pfm(scene / "gt_disp_lowres.pfm")
    params = formats.read_parameters(scene / "parameters.cfg")
    error = np.abs(_module().disparity_from_depth(depth, params) - disparity)
    assert np.median(error) < 1e-4 and (error > 0.01).mean() < 1e-3, np.percentile(error, [50, 99.9])
    back = _module().depth_from_disparity(disparity, params)
    assert np.percentile(np.abs(back - depth), 99) < 1e-3
    with pytest.raises(formats.LightFieldError, match="lack baseline_mm"):
        _module().disparity_from_depth(depth, formats.SceneParameters())


def test_rig_shifts_put_the_focus_plane_at_zero_disparity():
    """Pinhole projection with Blender's sensor shift (image coordinate =
    x f / (Z s) - shift, in sensor widths): a point on the focus plane stays
    put in every view; a nearer point moves by d (c - 4) to the left and by
    d (r - 4) upwards, d from the formula."""
    render = _module()
    rig = render.RigConfig(size=128)
    params = rig.params(0.0, 0.0)
    for depth in (rig.focus_distance_m, 3.2, 6.0):
        d = float(_module().disparity_from_depth(np.float64(depth), params))
        point = np.array([0.11, -0.07])
        centre = None
        for row, col in [(4, 4), (0, 4), (8, 4), (4, 0), (4, 8), (2, 7)]:
            x, y, shift_x, shift_y = rig.camera(row, col)
            u = (point[0] - x) * rig.focal_length_mm / (depth * rig.sensor_size_mm) - shift_x
            v = (point[1] - y) * rig.focal_length_mm / (depth * rig.sensor_size_mm) - shift_y
            pixel = np.array([(0.5 - v) * rig.size, (u + 0.5) * rig.size])   # (row, column)
            if centre is None:
                centre = pixel
            np.testing.assert_allclose(pixel, centre - d * np.array([row - 4, col - 4]), atol=1e-9)
        if depth == rig.focus_distance_m:
            assert d == pytest.approx(0.0, abs=1e-12)
    assert float(rig.depth_for_disparity(1.0)) < rig.focus_distance_m < float(
        rig.depth_for_disparity(-1.0))


def test_scene_draw_is_a_function_of_the_seed():
    render = _module()
    rig = render.RigConfig(size=64)
    assert render.sample_scene(3, rig, 4) == render.sample_scene(3, rig, 4)
    assert render.sample_scene(3, rig, 4) != render.sample_scene(4, rig, 4)
    shapes = {o["shape"] for seed in range(10) for o in render.sample_scene(seed, rig, 4)["objects"]}
    assert shapes == set(render.SHAPES)
    kinds = {o["material"]["kind"] for o in render.sample_scene(1, rig, 0)["objects"]}
    assert "image" not in kinds


@pytest.mark.slow
def test_tiny_render_obeys_the_disparity_convention(data_dir, tmp_path):
    """A 64x64 render (17 views, 4 samples): read back through the project's
    readers; the views warp onto the centre view with the GT far better than
    with the opposite sign or zero; the ray-cast GT's object at every pixel is
    the object Cycles shows there (no pixel's GT is a blend of two surfaces);
    the same seed gives the same scene; an interrupted scene is redone, a
    finished one skipped."""
    python = _render_python()
    out = tmp_path / "renders"
    (out / ".render_000004.tmp").mkdir(parents=True)
    (out / ".render_000004.tmp" / "input_Cam040.png").write_bytes(b"torn")
    args = [python, str(SCRIPT), "--out", str(out), "--size", "64", "--samples", "4",
            "--texture-dir", str(data_dir), "--check-ids"]
    done = subprocess.run(args + ["--scenes", "2", "--seed", "3"], capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "scene 2/2" in done.stdout
    assert sorted(p.name for p in out.iterdir()) == ["render_000003", "render_000004"]

    scene = out / "render_000003"
    lf = lightfield.read_light_field(scene)
    assert lf.shape == (64, 64) and len(lf.views) == 17
    params = lf.params
    assert params.category == "rendered" and params.image_resolution_x_px == 64
    assert params.disp_min <= lf.gt_disp.min() and lf.gt_disp.max() <= params.disp_max
    assert params.disp_max - params.disp_min > 2.0
    errors = {name: warp_error(lf, d, border=6)
              for name, d in (("gt", lf.gt_disp), ("minus", -lf.gt_disp),
                              ("zero", np.zeros_like(lf.gt_disp)))}
    assert errors["gt"] < 0.6 * errors["minus"] and errors["gt"] < 0.8 * errors["zero"], errors

    render = _module()
    import imageio.v3 as iio

    ids = render.decode_ids(iio.imread(scene / "ids.png"), json.loads((scene / "ids.json").read_text()))
    hit = np.load(scene / "object_index.npy")
    assert (ids == hit).mean() > 0.999

    stamp = (scene / "gt_disp_lowres.pfm").stat().st_mtime_ns
    again = tmp_path / "again"
    done = subprocess.run(args[:3] + [str(again)] + args[4:] + ["--scenes", "1", "--seed", "3"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    np.testing.assert_array_equal(formats.read_pfm(again / "render_000003" / "gt_disp_lowres.pfm"),
                                  lf.gt_disp)
    assert (again / "render_000003" / "scene.json").read_text() == (scene / "scene.json").read_text()
    done = subprocess.run(args + ["--scenes", "1", "--seed", "3"], capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0 and (scene / "gt_disp_lowres.pfm").stat().st_mtime_ns == stamp


def test_parameters_writer_round_trips_through_the_reader(tmp_path):
    """The renderer's cfg writer writes what read_parameters reads back, plus [meta] lines."""
    params = formats.SceneParameters(category="rendered", focal_length_mm=100.0,
                                     sensor_size_mm=35.0, fstop=100.0, image_resolution_x_px=512,
                                     image_resolution_y_px=512, num_cams_x=9, num_cams_y=9,
                                     baseline_mm=20.0, focus_distance_m=5.5, disp_min=-1.5,
                                     disp_max=2.25)
    path = tmp_path / "parameters.cfg"
    _module().write_parameters(path, params, {"seed": 7})
    assert formats.read_parameters(path) == params
    assert "seed = 7" in path.read_text().split("[meta]")[1]
