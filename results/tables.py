"""The model card's tables that have JSON records here, generated from them
(RESULTS.md holds the output; tests/test_results_tables.py checks it does).

    python results/tables.py            # prints every table in Markdown
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

WEIGHTS_LABELS = {"weights/epi_orm_hci.keras": "bundled", "epi_orm_hci": "bundled"}
"""Row labels of the weights the records name that the repository holds (the
bundled preset, under the path the records were written with); rows of other
weights are left out."""

PRESET = HERE.parent / "epi_orm_keras" / "presets" / "epi_orm_hci" / "metadata.json"

PILOTS = HERE.parent / "benchmarks" / "five_scenes" / "records"
PILOT_ARMS = {
    "A: antinous + synthetic, no teacher scenes": "pilot_A_log.csv",
    "B: + the four teacher scenes (every teacher pixel)": "long_run_log.csv",
    "C: + the teacher scenes less 2 px around their edges": "pilot_C_log.csv",
    "D: B from scratch (lr 1e-4)": "pilot_D_log.csv",
}
"""The five-scene pilot's arms and their training logs (B's is the long
run's, whose first 1,000 steps are the pilot)."""

LONG_RUN_ARM = "B: + the four teacher scenes (every teacher pixel)"
"""The arm the long run continues (its log is the long run's)."""

PAGES = {"long run": HERE.parent / "benchmarks" / "five_scenes" / "README.md"}
"""The page of each table that is not in the model card (RESULTS.md)."""

TEACHER_SCENES = ("greek", "kitchen", "rosemary", "vinyl")

LONG_RUN_SCENES = ("antinous", *TEACHER_SCENES)
"""The long run's held-out bands, truth first (``synthetic_val`` follows them)."""


def band_key(scene: str) -> str:
    """log.csv's BadPix 0.07 column of ``scene``'s held-out band."""
    from epi_orm_keras.config import MONITOR_METRIC, val_key
    from epi_orm_keras.sources import holdout_name

    return val_key(MONITOR_METRIC, holdout_name(scene))


TTA_COLUMNS = ("identity", "mean of 8", "median of 8", "mean of 4 (no transpose)")
COTTON = "cotton (every 5th pixel; reported only)"


def ablation_table(record: dict) -> str:
    """The reduced-budget ablation (experiments/ablation/ablation.py's JSON)."""
    lines = ["| variant | BadPix 0.07 | 0.03 | 0.01 | MSE*100 | MAE |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name, r in record["results"].items():
        lines.append(f"| {name} | {r['badpix_0.07']:.2f} | {r['badpix_0.03']:.2f} | "
                     f"{r['badpix_0.01']:.2f} | {r['mse_x100']:.2f} | {r['mae']:.3f} |")
    return "\n".join(lines)


def teacher_table(logs: dict) -> str:
    """The teacher labels' effect: the five-scene pilot's arms at 500 and 1,000
    steps on antinous' held-out band (truth) and the teacher bands at 1,000.
    ``logs``: ``{arm: log.csv rows}``."""
    lines = ["| arm | antinous band at 500 / 1,000 steps | mean (spread) | "
             "greek / kitchen / rosemary / vinyl bands at 1,000 |",
             "| --- | --- | --- | --- |"]
    for arm, rows in logs.items():
        at = {int(r["step"]): r for r in rows}
        truth = [float(at[step][band_key("antinous")]) for step in (500, 1000)]
        bands = [at[1000].get(band_key(scene)) for scene in TEACHER_SCENES]
        taught = " / ".join(f"{float(b):.2f}" for b in bands) if all(bands) else "not scored"
        lines.append(f"| {arm} | {truth[0]:.2f} / {truth[1]:.2f} | {sum(truth) / 2:.2f} "
                     f"({abs(truth[0] - truth[1]):.2f}) | {taught} |")
    return "\n".join(lines)


def long_run_table(rows: list) -> str:
    """The five-scene long run's validations (its log.csv rows, steps counted
    from the run's start): BadPix 0.07 of each band by step, the best truth
    band in bold."""
    from epi_orm_keras.config import MONITOR_METRIC, val_key

    keys = [*map(band_key, LONG_RUN_SCENES), val_key(MONITOR_METRIC, "synthetic_val")]
    rows = [r for r in rows if r.get(keys[0])]
    best = min(rows, key=lambda r: float(r[keys[0]]))
    names = ["antinous (truth)", *TEACHER_SCENES, "synthetic_val"]
    lines = ["| step | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(names)]
    for r in rows:
        cells = [f"{float(r[key]):.2f}" for key in keys]
        if r is best:
            cells[0] = f"**{cells[0]}**"
        lines.append(f"| {int(r['step']):,} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def tta_table(validation: dict, holdout_all: dict) -> str:
    """Test-time symmetries (benchmarks/tta.py's JSON): BadPix 0.07 / MSE*100
    per way of combining the 8 predictions, per weights file and pixel set."""
    lines = ["| weights | pixels | single prediction (the original) | mean of 8 | "
             "median of 8 (`--tta`) | mean of 4 (no transpose) |",
             "| --- | --- | --- | --- | --- | --- |"]

    def row(weights, name, figures):
        pixels = figures["identity"]["pixels"]
        where = "cotton" if name == COTTON else name
        note = " (reported only)" if name == COTTON else ""
        cells = " | ".join(f"{figures[c]['badpix_0.07']:.2f} / {figures[c]['mse_x100']:.3f}"
                           for c in TTA_COLUMNS)
        return f"| {WEIGHTS_LABELS.get(weights, weights)} | {where}, {pixels:,} px{note} | {cells} |"

    for weights, sets in validation.items():
        if weights not in WEIGHTS_LABELS:
            continue
        for name in ("antinous_holdout", "all", "synthetic_val", COTTON):
            if name == "all":
                if weights in holdout_all:
                    lines.append(row(weights, "antinous_holdout", holdout_all[weights]
                                     ["antinous_holdout"]).replace("antinous_holdout, ",
                                                                   "antinous_holdout, all "))
            elif name in sets:
                lines.append(row(weights, name, sets[name]))
    return "\n".join(lines)


def headline_table(metadata: dict, paper: dict) -> str:
    """Cotton's full-map figures of the bundled preset (its metadata.json) beside the paper's."""
    lines = ["| weights | prediction | BadPix 0.07 | 0.03 | 0.01 | MSE*100 |",
             "| --- | --- | --- | --- | --- | --- |"]
    for key, what in (("cotton", "single (the paper's), fp32"),
                      ("cotton_tta", "`--tta` (median of 8 symmetric copies), fp32")):
        m = metadata[key]
        lines.append(f"| bundled `epi_orm_hci` ({metadata['steps']:,} steps) | {what} | "
                     f"{m['badpix_0.07']:.2f} | {m['badpix_0.03']:.2f} | {m['badpix_0.01']:.2f} | "
                     f"{m['mse_x100']:.3f} |")
    for name, (badpix, mse) in paper.items():
        lines.append(f"| {name} (as in the paper's table; 750k steps, 16 scenes) | single | "
                     f"{badpix:.3f} | - | - | {mse:.3f} |")
    return "\n".join(lines)


def confidence_table(record: dict) -> str:
    """The sparsification curve (benchmarks/confidence.py's JSON)."""
    shares = [f"{round(100 * f)} %" for f in record["fractions"]]
    lines = ["| prediction, ranked by the confidence | " + " | ".join(shares) + " | AUSE |",
             "| --- | " + " | ".join("---" for _ in shares) + " | --- |"]
    for key, name in (("median_of_8", "median of 8 (`--tta`)"), ("single", "single prediction")):
        r = record[key]
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in r["badpix_0.07"])
                     + f" | {r['ause_badpix_0.07']:.2f} |")
    return "\n".join(lines)


def tables() -> dict:
    """``{title: Markdown table}`` from the records in this folder and the preset's."""
    read = lambda name: json.loads((HERE / name).read_text())  # noqa: E731
    from epi_orm_keras.hci import PAPER_RESULTS

    paper = {name: PAPER_RESULTS["cotton"][name] for name in ("EPI-ORM", "EPINET")
             if name in PAPER_RESULTS["cotton"]}
    logs = {arm: list(csv.DictReader((PILOTS / name).open())) for arm, name in PILOT_ARMS.items()}
    return {"headline": headline_table(json.loads(PRESET.read_text()), paper),
            "confidence": confidence_table(read("confidence_cotton.json")),
            "ablation": ablation_table(read("ablation.json")),
            "teacher": teacher_table(logs),
            "tta": tta_table(read("tta_validation.json"), read("tta_holdout_all.json")),
            "long run": long_run_table(logs[LONG_RUN_ARM])}


def main(argv=None) -> int:
    for title, table in tables().items():
        print(f"{title}:\n\n{table}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
