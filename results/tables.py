"""The model card's tables that have JSON records here, generated from them
(RESULTS.md holds the output; tests/test_results_tables.py checks it does).

    python results/tables.py            # prints every table in Markdown
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

WEIGHTS_LABELS = {"weights/epi_orm_hci.keras": "bundled",   # the bundled preset, as the records name it
                  "runs/long17/best.keras": "long17 best.keras",
                  "runs/long17/last.keras": "long17 last.keras"}
"""Row labels of the weights files the records name."""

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
        for name in ("antinous_holdout", "all", "synthetic_val", COTTON):
            if name == "all":
                if weights in holdout_all:
                    lines.append(row(weights, "antinous_holdout", holdout_all[weights]
                                     ["antinous_holdout"]).replace("antinous_holdout, ",
                                                                   "antinous_holdout, all "))
            elif name in sets:
                lines.append(row(weights, name, sets[name]))
    return "\n".join(lines)


def tables() -> dict:
    """``{title: Markdown table}`` from the records in this folder."""
    read = lambda name: json.loads((HERE / name).read_text())  # noqa: E731
    return {"ablation": ablation_table(read("ablation.json")),
            "tta": tta_table(read("tta_validation.json"), read("tta_holdout_all.json"))}


def main(argv=None) -> int:
    for title, table in tables().items():
        print(f"{title}:\n\n{table}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
