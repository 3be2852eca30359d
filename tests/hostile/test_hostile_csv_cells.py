"""CSV outputs against formula injection: a text cell a spreadsheet would run (it starts
with = + - @, tab or CR) is written with a leading ', numbers stay numbers, and geograph's
own readers give the text back as it was."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from dataset_fixtures import VocImage, make_voc
from map_fixtures import save_tiny_checkpoint, tiny_model

from geograph_cli.export.vector import detections_layer, read_layer, write_layers
from geograph_cli.files import plain_text, spreadsheet_text
from geograph_cli.synth.writers import write_csv

PAYLOADS = ['=HYPERLINK("evil.example","x")', "+cmd", "-2+3", "@SUM(A1)", "\tx", "\rx",
            "'=already quoted", "''@twice", "'plain", "'", "-", "plain", "", "a=b"]
FORMULA_START = ("=", "+", "-", "@", "\t", "\r")

pytestmark = pytest.mark.usefixtures("one_torch_thread_module")


def _cells(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _safe(cell: str) -> bool:
    return not cell.startswith(FORMULA_START)


def test_spreadsheet_text_quotes_formula_starts_and_round_trips() -> None:
    for text in PAYLOADS:
        quoted = spreadsheet_text(text)
        assert isinstance(quoted, str) and _safe(quoted), repr(text)
        assert plain_text(quoted) == text, repr(text)
    assert spreadsheet_text("=1")[0] == "'" and spreadsheet_text("plain") == "plain"
    assert spreadsheet_text("'plain") == "'plain"  # not a formula: left as it is
    for number in (-118.1445, -3, 0.0, np.float64(-1.5), None):
        assert spreadsheet_text(number) is number  # numbers are never quoted


def test_csv_cells_that_start_a_formula_are_quoted(tmp_path) -> None:
    n = len(PAYLOADS)
    layer = detections_layer(PAYLOADS, np.ones((n, 4)), np.full(n, 0.5), np.arange(n),
                             np.full(n, 34.1478), np.full(n, -118.1445),
                             list(reversed(PAYLOADS)))
    out = tmp_path / "d.csv"
    write_layers(out, {"detections": layer})
    rows = _cells(out)
    assert len(rows) == n
    for row in rows:
        assert _safe(row["image"]) and _safe(row["class"]), row
        assert row["lon"] == "-118.1445" and float(row["lon"]) == -118.1445  # a number
    back = read_layer(out)
    assert back["image"].fillna("").tolist() == PAYLOADS
    assert back["class"].fillna("").tolist() == list(reversed(PAYLOADS))
    assert np.allclose(back.geometry.x, -118.1445)


def test_synth_truth_csv_quotes_text_but_not_numbers(tmp_path) -> None:
    out = tmp_path / "objects.csv"
    write_csv(out, ["instance_id", "class_name", "lat", "lon"],
              [[1, "=cmd|' /C calc'!A0", 34.1478, -118.1445], [2, "tree", -33.9, 151.2]])
    rows = _cells(out)
    assert rows[0]["class_name"] == "'=cmd|' /C calc'!A0" and rows[1]["class_name"] == "tree"
    assert rows[0]["lon"] == "-118.14450000" and rows[1]["lat"] == "-33.90000000"


def test_map_csv_layers_quote_payload_image_and_class_names(tmp_path, cli) -> None:
    """Images named like formulas and a checkpoint whose class is one, mapped to CSV with
    every layer: no cell of any layer starts a formula, and the map reads back as named."""
    names = ['=HYPERLINK("evil.example","x")', "+cmd", "-2+3", "@SUM(A1)"]
    images = [VocImage(name, lon=-118.1445 + i * 5e-5, yaw="90") for i, name in enumerate(names)]
    make_voc(tmp_path / "src", images, {"train": names})
    evil_class = '=HYPERLINK("evil.example","class")'
    save_tiny_checkpoint(tmp_path / "evil.pt", tiny_model(), [evil_class])
    assert cli("prepare", tmp_path / "src", "--out", tmp_path / "data").code == 0
    res = cli("map", tmp_path / "data", "--model", tmp_path / "evil.pt", "-o",
              tmp_path / "m.csv", "--all-layers", "--score-thr", "0.005", "--workers", "0",
              "--min-views", "1", "--min-score", "0")
    assert res.code == 0, res.stderr
    layers = {name: tmp_path / f"m.{name}.csv" for name in
              ("objects", "detections", "cameras", "rays")}
    for name, path in layers.items():
        rows = _cells(path)
        assert rows, name
        for row in rows:
            for column, cell in row.items():
                if column in ("lat", "lon"):
                    float(cell)  # coordinates stay numbers (negative longitudes unquoted)
                    continue
                try:
                    float(cell)
                except ValueError:
                    assert _safe(cell), (name, column, cell)
    assert {row["image"] for row in _cells(layers["cameras"])} == {f"'{n}" for n in names}
    assert {row["class"] for row in _cells(layers["objects"])} == {f"'{evil_class}"}
    assert set(read_layer(layers["cameras"])["image"]) == set(names)
    assert set(read_layer(layers["detections"])["class"]) == {evil_class}
