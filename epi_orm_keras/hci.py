"""Facts of the HCI 4D Light Field Benchmark (Honauer et al., ACCV 2016) and
of the paper's use of it (Tables 3-4): the grid, file names, scene lists,
evaluation border and published numbers. Not settings.
"""

from __future__ import annotations

from pathlib import Path
from .errors import EpiOrmError

GRID = 9
"""Angular resolution: 9x9 views per scene."""

CENTRE_VIEW = GRID // 2
"""Index of the centre view along each angular axis (view (4, 4), input_Cam040)."""

EVAL_BORDER = 15
"""Pixels excluded at each image edge by the benchmark's metrics (482x482 of 512x512)."""

GT_FILE = "gt_disp_lowres.pfm"
"""Ground-truth disparity of a scene folder (PFM, centre view)."""

CFG_FILE = "parameters.cfg"
"""Camera rig and disparity range of a scene folder."""

BENCHMARK_SCENES = {
    "training": ("boxes", "cotton", "dino", "sideboard"),
    "stratified": ("backgammon", "dots", "pyramids", "stripes"),
    "test": ("bedroom", "bicycle", "herbs", "origami"),
    "additional": ("antinous", "boardgames", "dishes", "greek", "kitchen", "medieval2", "museum",
                   "pens", "pillows", "platonic", "rosemary", "table", "tomb", "tower", "town",
                   "vinyl"),
}
"""The benchmark's scenes by category folder."""

SUBMISSION_SCENES = (BENCHMARK_SCENES["stratified"] + BENCHMARK_SCENES["training"]
                     + BENCHMARK_SCENES["test"])
"""The scenes a benchmark submission holds (the web evaluation scores these 12)."""

SUBMISSION_SHAPE = (512, 512)
"""The size of every map in a submission."""

TRAINING_SCENES = BENCHMARK_SCENES["additional"]
"""The 16 scenes the paper trains on (Sec. 4.1)."""

NO_GT_SCENES = ("greek", "kitchen", "rosemary", "vinyl")
"""The ``additional/`` scenes of this project's dataset folder that come without
GT (the benchmark withholds it): sources of textures and of the studies'
unlabelled data, never of labels."""

BENCHMARK_URL = "https://lightfield-analysis.uni-konstanz.de/"
"""Where the benchmark is downloaded (after registration; CC BY-NC-SA 4.0)."""

PAPER_RESULTS = {
    # scene: {method: (BadPix 0.07, MSE*100)}, paper Tables 3-4.
    "boxes": {"EPI-ORM": (13.373, 4.189), "EPINET": (14.190, 6.440)},
    "cotton": {"EPI-ORM": (0.869, 0.313), "EPINET": (0.810, 0.270)},
    "dino": {"EPI-ORM": (2.814, 0.336), "EPINET": (2.970, 0.940)},
    "sideboard": {"EPI-ORM": (5.580, 0.733), "EPINET": (6.260, 0.770)},
    "backgammon": {"EPI-ORM": (2.511, 1.403), "EPINET": (4.130, 4.700)},
    "dots": {"EPI-ORM": (25.930, 6.754), "EPINET": (9.370, 3.320)},
    "pyramids": {"EPI-ORM": (0.240, 0.016), "EPINET": (0.540, 0.020)},
    "stripes": {"EPI-ORM": (5.893, 1.263), "EPINET": (5.310, 1.160)},
}

TEST_SCENES = tuple(PAPER_RESULTS)
"""The paper's eight test scenes: never used for training or model selection."""

HELD_OUT_CATEGORIES = ("training", "stratified", "test")
"""Benchmark category folders whose scenes are never a source of training,
pseudo-labelling, textures or model selection: the paper's reported scenes
and the benchmark's hidden-GT test scenes. The guard goes by scene name and by
category folder; a copy of such a scene under another name in another folder
is not recognised (there is no content check)."""


class HeldOutSceneError(EpiOrmError, ValueError):
    """A benchmark test or reported scene offered as a training-side source."""


def check_source_scene(name: str, role: str, path=None) -> None:
    """Raise HeldOutSceneError for a held-out benchmark scene offered as a
    ``role`` source ("training scene", ...), by name or inside
    :data:`HELD_OUT_CATEGORIES`, judged on every spelling: ``name`` and
    ``path`` as given (``training/cotton``, ``a/../training/cotton``) and
    ``path`` with its symlinks resolved."""
    spellings = [Path(str(name))]
    if path is not None:
        spellings += [Path(path), Path(path).resolve()]
    for spelled in spellings:
        scene, folder = spelled.name, spelled.parent.name
        category = next((c for c in HELD_OUT_CATEGORIES if scene in BENCHMARK_SCENES[c]), None)
        if category is None and folder in HELD_OUT_CATEGORIES and (path is not None
                                                                  or "/" in str(name)):
            category = folder
        if category is not None or scene in TEST_SCENES:
            where = f"{path}: " if path is not None else ""
            what = ("one of the paper's reported scenes" if scene in TEST_SCENES
                    else "a benchmark scene")
            real = f" ({spelled})" if spelled.name != Path(str(name)).name else ""
            in_folder = f" (benchmark folder {category}/)" if category else ""
            raise HeldOutSceneError(
                f"{where}{scene!r}{real} is {what}{in_folder}, held out from every training, "
                f"pseudo-labelling and validation source; it cannot be a {role}")
