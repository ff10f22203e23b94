"""Facts of the HCI 4D Light Field Benchmark (Honauer et al., ACCV 2016) and of
the EPI-ORM paper's use of it, in one place.

Everything here is a property of the benchmark or of the paper, not a setting:
the angular grid, the file names of a scene folder, the scene lists, the
evaluation border, the paper's test scenes and their published numbers
(paper Tables 3-4).
"""

from __future__ import annotations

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

TRAINING_SCENES = BENCHMARK_SCENES["additional"]
"""The 16 scenes the paper trains on (Sec. 4.1)."""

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
