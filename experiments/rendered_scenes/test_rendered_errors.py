"""rendered_errors.py: the pixel classes from a scene's record, the
local contrast against a direct window mean, and the per-group figures."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _module():
    spec = importlib.util.spec_from_file_location("rendered_errors",
                                                  HERE / "rendered_errors.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_pixel_classes_follow_the_scene_record(tmp_path):
    errors = _module()
    objects = [{"material": {"kind": "image", "roughness": 0.9, "metallic": 0.0}},    # backdrop
               {"material": {"kind": "wave", "roughness": 0.1, "metallic": 0.5}},     # stripes first
               {"material": {"kind": "noise", "roughness": 0.2, "metallic": 0.0}},    # glossy
               {"material": {"kind": "checker", "roughness": 0.8, "metallic": 0.3}},  # glossy (metal)
               {"material": {"kind": "voronoi", "roughness": 0.6, "metallic": 0.0}}]  # matte
    (tmp_path / "scene.json").write_text(json.dumps({"objects": objects}))
    index = np.array([[0, 1, 2], [3, 4, 0]], dtype=np.int16)
    np.save(tmp_path / "object_index.npy", index)
    ys, xs = np.array([0, 0, 0, 1, 1, 1]), np.array([0, 1, 2, 0, 1, 2])
    got = [errors.CLASSES[i] for i in errors.pixel_classes(tmp_path, ys, xs)]
    assert got == ["backdrop", "stripes", "glossy", "glossy", "matte", "backdrop"]


def test_local_contrast_is_the_window_mean_of_the_gradient():
    errors = _module()
    rng = np.random.default_rng(0)
    centre = rng.integers(0, 256, (30, 40, 3)).astype(np.uint8)
    grey = centre.astype(np.float32).mean(axis=-1)
    gy, gx = np.gradient(grey)
    magnitude = np.hypot(gx, gy)
    r = errors.TEXTURE_WINDOW // 2
    padded = np.pad(magnitude, r, mode="edge")
    ys, xs = np.array([0, 5, 15, 29, 29]), np.array([0, 7, 20, 39, 3])
    expected = [padded[y:y + 2 * r + 1, x:x + 2 * r + 1].mean() for y, x in zip(ys, xs)]
    np.testing.assert_allclose(errors.local_contrast(centre, ys, xs), expected, rtol=1e-4)


def test_group_figures():
    errors = _module()
    e = np.array([0.0, 0.1, -0.2, 0.05])
    groups = {"a": np.array([True, True, False, False]), "none": np.zeros(4, dtype=bool)}
    out = errors.group_figures(e, groups)
    assert out["a"] == {"pixels": 2, "share": 50.0, "badpix_0.07": 50.0,
                        "mean_error": 0.05}
    assert out["none"]["pixels"] == 0 and out["none"]["badpix_0.07"] is None
