"""The model card's generated tables are those its JSON records give."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_results_page_holds_the_generated_tables():
    spec = importlib.util.spec_from_file_location("tables", ROOT / "results" / "tables.py")
    tables = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tables)
    generated = tables.tables()
    assert set(generated) == {"headline", "confidence", "ablation", "teacher", "tta", "long run"}
    for title, table in generated.items():
        assert table in tables.PAGES.get(title, ROOT / "RESULTS.md").read_text(), title
    # The numbers come from the records: the bundled weights' median of 8 on
    # antinous' 8,192 held-out pixels.
    assert "| bundled | antinous_holdout, 8,192 px | 28.78 / 1.798 | 24.00 / 1.415 | 23.68 / 1.399" \
        in generated["tta"]
    # The headline quotes the preset's record; the confidence table its JSON.
    assert "| bundled `epi_orm_hci` (35,000 steps) | single (the paper's), fp32 | 12.96 | 42.65 " \
        in generated["headline"]
    assert "| median of 8 (`--tta`) | 0.64 | 1.17 | 2.14 | 2.36 |" in generated["confidence"]
    assert "long17" not in generated["tta"]
    # The teacher scenes' pilot from its logs: B's antinous band at 500 / 1,000 steps.
    assert "| B: + the four teacher scenes (every teacher pixel) | 34.53 / 32.40 | 33.47 (2.14) |" \
        in generated["teacher"]                 # weights the repository lacks
    # The long run's table from its log: its first validation; one best truth band in bold.
    assert "| 500 | 34.53 | 52.76 | 11.61 | 55.24 | 10.88 | 34.68 |" in generated["long run"]
    assert generated["long run"].count("**") == 2
