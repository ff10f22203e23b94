"""Property-based fuzzing of the file readers: any bytes either parse or raise
the project's own :class:`formats.LightFieldError` (which names the file), never
anything else. Fixed example budgets, derandomised, so CI runs the same cases."""

from __future__ import annotations

import shutil

import imageio.v3 as iio
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from epi_orm_keras import formats, hci, lightfield

BUDGET = settings(max_examples=150, deadline=None, derandomize=True)

PFM_HEADERS = st.sampled_from([b"Pf\n4 3\n-1\n", b"PF\n2 2\n1.0\n", b"Pf 1 1 -1 ", b"Pf\n0 3\n-1\n",
                               b"Pf\n-2 3\n-1\n", b"Pf\n4 3\n0\n", b"Pf\n1e3 2\n-1\n",
                               b"Pf\n4 3\nnan\n", b"PF\n99999999 99999999\n-1\n", b"P6\n4 3\n255\n",
                               b""])


def _parses_or_names_the_file(read, path):
    try:
        read(path)
    except formats.LightFieldError as exc:
        assert path.name in str(exc)


@BUDGET
@given(header=PFM_HEADERS, body=st.binary(max_size=200))
def test_pfm_reader(tmp_path_factory, header, body):
    path = tmp_path_factory.getbasetemp() / "fuzz.pfm"
    path.write_bytes(header + body)
    _parses_or_names_the_file(formats.read_pfm, path)


CFG_TEXT = st.text(alphabet=st.sampled_from(list("[]=:%#;\n\t -.0123456789abcdefmnopstx_é")),
                   max_size=120)


@BUDGET
@given(payload=st.one_of(st.binary(max_size=200), CFG_TEXT.map(lambda t: t.encode("utf-8")),
                         CFG_TEXT.map(lambda t: ("[meta]\n" + t).encode("utf-8"))))
def test_cfg_reader(tmp_path_factory, payload):
    path = tmp_path_factory.getbasetemp() / "parameters.cfg"
    path.write_bytes(payload)
    _parses_or_names_the_file(formats.read_parameters, path)


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    """A valid 8x8 scene: 17 cross views, GT, cfg and a mask."""
    folder = tmp_path_factory.mktemp("template") / "scene"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for row, col in dict.fromkeys(lightfield.cross_views()):
        iio.imwrite(folder / f"input_Cam{9 * row + col:03d}.png",
                    rng.integers(0, 256, (8, 8, 3), dtype=np.uint8))
    formats.write_pfm(folder / hci.GT_FILE, rng.uniform(-1, 1, size=(8, 8)).astype(np.float32))
    (folder / hci.CFG_FILE).write_text("[meta]\ndisp_min = -1.0\ndisp_max = 1.0\n"
                                      "image_resolution_x_px = 8\nimage_resolution_y_px = 8\n")
    iio.imwrite(folder / "mask_planes_lowres.png", np.full((8, 8), 255, np.uint8))
    assert lightfield.read_light_field(folder).gt_disp.shape == (8, 8)
    return folder


TARGETS = st.sampled_from(["input_Cam040.png", "input_Cam013.png", hci.GT_FILE, hci.CFG_FILE,
                           "mask_planes_lowres.png"])
PNG_LIKE = st.one_of(st.binary(max_size=300),
                     st.binary(max_size=200).map(lambda b: b"\x89PNG\r\n\x1a\n" + b))


@BUDGET
@given(target=TARGETS, payload=PNG_LIKE, truncate=st.integers(0, 400))
def test_light_field_folder_reader(template, tmp_path_factory, target, payload, truncate):
    """One file of a valid scene replaced by arbitrary bytes, or by a truncated
    copy of itself."""
    folder = tmp_path_factory.getbasetemp() / "fuzzed_scene"
    if folder.exists():
        shutil.rmtree(folder)
    shutil.copytree(template, folder)
    original = (template / target).read_bytes()
    data = payload if truncate % 2 else original[:truncate]
    (folder / target).write_bytes(data)
    try:
        lf = lightfield.read_light_field(folder)
    except formats.LightFieldError as exc:
        assert target in str(exc) or str(folder) in str(exc)
    else:
        assert lf.centre.shape == (8, 8, 3)
