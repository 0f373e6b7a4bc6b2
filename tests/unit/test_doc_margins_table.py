"""docs/analysis.md's margins table is what its command gives: the linear model's columns
of every row are re-computed (bench.bench_margins --designs; the simulator's columns are
the bench's to re-run)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from bench.bench_margins import DESIGNS, model_cells

DOC = Path(__file__).resolve().parents[2] / "docs" / "analysis.md"


def doc_rows() -> dict[str, list[str]]:
    text = DOC.read_text()
    section = text[text.index("### The designs' margins"):]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and cells[0] in DESIGNS:
            rows.setdefault(cells[0], cells)
    return rows


NUMBER = re.compile(r"\d+\.\d+")


def same_cell(doc: str, got: str) -> bool:
    """Equal text, numbers within one unit of their last printed digit (BLAS may differ)."""
    if NUMBER.sub("#", doc) != NUMBER.sub("#", got):
        return False
    for a, b in zip(NUMBER.findall(doc), NUMBER.findall(got)):
        if abs(float(a) - float(b)) > 1.01 * 10.0 ** -len(a.split(".")[1]):
            return False
    return True


@pytest.mark.parametrize("name", DESIGNS)
def test_model_columns_of_the_margins_table(name):
    row = doc_rows()[name]
    for doc, got in zip(row[:6], model_cells(name)):
        assert same_cell(doc, got), (doc, got)
