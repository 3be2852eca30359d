"""An empty map in every format reads back as an empty map: GeoJSON and KML keep no
columns for a layer without features, and a CSV keeps them untyped; the reader gives a
layer of ours its columns (and dtypes) back, so view and eval take it."""

from __future__ import annotations

import numpy as np
import pytest
from hostile_fixtures import VocImage, make_voc

from geograph_cli.export.vector import (
    LAYER_COLUMNS,
    SUFFIXES,
    cameras_layer,
    detections_layer,
    objects_layer,
    rays_layer,
    read_layer,
    write_layers,
)

NONE = np.zeros(0)


def _empty_layers() -> dict:
    return {
        "objects": objects_layer(NONE, NONE, NONE, NONE.astype(int), NONE, [],
                                 extra={"residual_m": NONE}),
        "detections": detections_layer([], np.zeros((0, 4)), NONE, NONE.astype(int), NONE,
                                       NONE, []),
        "cameras": cameras_layer(NONE, NONE, NONE, []),
        "rays": rays_layer(NONE, NONE, NONE, NONE, NONE.astype(int),
                           {"image": np.array([], dtype=object), "bearing_deg": NONE}),
    }


@pytest.mark.parametrize("suffix", list(SUFFIXES))
def test_an_empty_map_reads_back_with_its_columns_in_every_format(tmp_path,
                                                                  suffix: str) -> None:
    out = tmp_path / f"m{suffix}"
    written = write_layers(out, _empty_layers(), all_layers=True)
    for name, columns in LAYER_COLUMNS.items():
        path = out if suffix == ".gpkg" else out.with_name(f"m.{name}{suffix}")
        assert path in written
        frame = read_layer(path, name)
        assert len(frame) == 0
        for column, dtype in columns.items():
            assert column in frame.columns, (suffix, name, column)
            assert frame[column].dtype == dtype, (suffix, name, column)


@pytest.mark.parametrize("suffix", [".geojson", ".kml"])
def test_view_and_eval_take_an_empty_geojson_or_kml_map(tmp_path, cli, suffix: str) -> None:
    out = tmp_path / f"m{suffix}"
    write_layers(out, _empty_layers(), all_layers=True)
    objects = out.with_name(f"m.objects{suffix}")
    res = cli("view", objects, "-o", tmp_path / "page.html")
    assert res.code == 0, res.stderr
    assert "0 objects" in res.stderr
    names = [f"p{i}" for i in range(4)]
    src = make_voc(tmp_path / "src", [VocImage(n) for n in names], {"test": names})
    assert cli("prepare", src, "--out", tmp_path / "data").code == 0
    res = cli("eval", "--haversine", objects, "--truth", tmp_path / "data", "--split", "test")
    assert res.code == 0, res.stderr
    assert "Traceback" not in res.stderr and "no 'score' column" not in res.stderr
