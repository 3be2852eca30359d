"""benchmarks/render_results.py: result files become tables, in docs/results.md and in
marked blocks of other pages."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(module)
    return module


RESULT = {
    "suite": "real_photos", "command": "python benchmarks/real_photos.py --data d",
    "commit": "abc1234", "machine": {"cpu_count": 2, "platform": "Linux", "python": "3.11"},
    "models": [{"model": "m.pt", "images": 12, "ap50": 0.61234, "ap50_95_all_classes": 0.25,
                "recall_by_height_px": {"0-16": {"found": 0, "total": 0},
                                        "16-32": {"found": 1, "total": 4}}}],
    "leave_one_out": [{"place": "lund", "minutes": 10.0,
                       "before": {"ap50": 0.1, "images": 29},
                       "after": {"ap50": float("nan"), "images": 29}}],
}


def test_results_render_as_tables_with_their_command_and_commit(tmp_path: Path) -> None:
    render = load("render_results")
    results = tmp_path / "results"
    results.mkdir()
    (results / "real_photos.json").write_text(json.dumps(RESULT))
    (results / "other.json").write_text(json.dumps({"suite": "unknown"}))
    page = render.render(render.sections(results))
    assert "| `m.pt` | 12 | 0.612 | 0.250 | 16-32: 1/4 |" in page
    assert "| lund | 10 | 29 | 0.100 | – |" in page  # NaN shows as a dash
    assert "python benchmarks/real_photos.py --data d" in page and "abc1234" in page


def test_marked_blocks_are_replaced_and_the_rest_of_the_page_kept(tmp_path: Path) -> None:
    render = load("render_results")
    results = tmp_path / "results"
    results.mkdir()
    (results / "real_photos.json").write_text(json.dumps(RESULT))
    text = ("# Page\n\nbefore\n<!-- results:real_photos -->\nold table\n<!-- /results -->\n"
            "after\n<!-- results:nosuch -->\nx\n<!-- /results -->\n")
    filled = render.fill_blocks(text, render.sections(results))
    assert "old table" not in filled and "| `m.pt` | 12 | 0.612" in filled
    assert filled.startswith("# Page\n\nbefore\n") and "after\n" in filled
    assert "(no result yet)" in filled and "## Detection" not in filled
    assert render.fill_blocks(filled, render.sections(results)) == filled  # idempotent
