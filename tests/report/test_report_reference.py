"""The report's text does not change when the report gets faster.

``tests/data/reference_report.json`` holds SHA-256 digests of ``report.md`` written from the
stored reference trial tables (``tests/data/reference_<sweep>.parquet``: simulator output for
fixed seeds) as the code wrote it before the report's speed work (issue 10): Experiments A and
B with the paper's two methods, and with all three (the extension's sections). The test
writes the same reports and requires the same bytes (digest and line count).

A change that must alter the text regenerates the digests with
``python tests/report/test_report_reference.py --regenerate`` and says which text changed
and why in its commit message.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import pandas as pd
import pytest

from mdteleop.report.markdown import write_report

DATA = Path(__file__).resolve().parents[1] / "data"
DIGESTS = DATA / "reference_report.json"
REPORTS = {"paper": ("reference_a_paper", "reference_b_paper"),
           "extended": ("reference_a_extended", "reference_b_extended")}
PARAMS = [{"name": "reaction time", "value": 0.2, "unit": "s", "source": "test"},
          {"name": "gain | pipe", "value": 1.5, "unit": "", "source": "escaped cell"}]


def report_text(name: str, out: Path) -> str:
    df_a, df_b = (pd.read_parquet(DATA / f"{table}.parquet") for table in REPORTS[name])
    path = write_report(out, df_a, df_b, params_table=PARAMS, assumptions=["a fixed assumption"],
                        settings={"report": name})
    return path.read_text(encoding="utf-8")


def digest(text: str) -> dict:
    return {"sha256": hashlib.sha256(text.encode("utf-8")).hexdigest(),
            "lines": text.count("\n") + 1}


@pytest.mark.parametrize("name", sorted(REPORTS))
def test_report_text_is_the_reference_one(name, tmp_path):
    text = report_text(name, tmp_path)
    assert "## Experiment A" in text and "## Experiment B" in text
    assert digest(text) == json.loads(DIGESTS.read_text())[name]


def regenerate() -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        digests = {name: digest(report_text(name, Path(tmp) / name)) for name in sorted(REPORTS)}
    DIGESTS.write_text(json.dumps(digests, indent=1) + "\n")
    print(f"wrote {DIGESTS.name} in {DATA}")


if __name__ == "__main__":
    if sys.argv[1:] != ["--regenerate"]:
        sys.exit("usage: python tests/report/test_report_reference.py --regenerate")
    regenerate()
