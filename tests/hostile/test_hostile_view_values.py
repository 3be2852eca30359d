"""geograph view on maps with values no map run writes: rows are left out by reason, a map
with nothing left to show is refused in one line, photos in --images are matched on the
path the map records; and a seeded fuzz of mutated GeoPackages meets no traceback.

The maps are written column by column with pyogrio (not the project's writer, which
would refuse or convert the odd values), so the reader sees what another tool could
leave in a file.
"""

from __future__ import annotations

import base64
import json
import os
import random
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import pytest
import shapely
from hostile_fixtures import assert_one_line

CRS = "EPSG:4326"
LAT = 34.15 + np.array([0.0, 0.0002, 0.0004])
LON = -118.14 + np.array([0.0, 0.0001, 0.0002])
SEED = 27
N = max(8, int(os.environ.get("GEOGRAPH_FUZZ_N", "400")) // 20)


def write_photo(path: Path, colour: tuple[int, int, int] = (40, 200, 40)) -> Path:
    """A 200x100 photo: a square of colour (BGR) at x 80..120, y 30..70, on grey."""
    image = np.full((100, 200, 3), 128, dtype=np.uint8)
    image[30:70, 80:120] = colour
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image)
    return path


def base_layers(photo: Path | str) -> dict[str, gpd.GeoDataFrame]:
    """The layers of a 3-object map as geograph map writes them (one photo, 3 cameras)."""
    points = gpd.GeoSeries(shapely.points(LON, LAT), crs=CRS)
    cams = gpd.GeoSeries(shapely.points(LON, LAT - 0.0001), crs=CRS)
    lines = gpd.GeoSeries(shapely.linestrings(
        [[(x, y - 0.0001), (x, y)] for x, y in zip(LON, LAT, strict=True)]), crs=CRS)
    return {
        "objects": gpd.GeoDataFrame({"id": [0, 1, 2], "class": ["tree", "tree", "sign"],
                                     "score": [0.95, 0.5, 0.1], "n_views": [2, 2, 1]},
                                    geometry=points),
        "detections": gpd.GeoDataFrame({
            "image": ["a"] * 3, "class": ["tree", "tree", "sign"],
            "xmin": [80.0] * 3, "ymin": [30.0] * 3, "xmax": [120.0] * 3, "ymax": [70.0] * 3,
            "score": [0.9, 0.8, 0.7], "object_id": [0, 1, 2], "image_path": [str(photo)] * 3},
            geometry=points.copy()),
        "cameras": gpd.GeoDataFrame({"image": ["a", "b", "c"], "heading": [0.0, 90.0, 180.0]},
                                    geometry=cams),
        "rays": gpd.GeoDataFrame({"object_id": [0, 1, 2], "image": ["a", "b", "c"]},
                                 geometry=lines),
    }


def write_gpkg(path: Path, layers: dict[str, Any]) -> Path:
    """Each layer as it is (any column types, any geometry kinds) into one GeoPackage."""
    for name, frame in layers.items():
        pyogrio.write_dataframe(frame, path, layer=name, driver="GPKG")
    return path


def view(cli: Callable[..., Any], map_path: Path, *args: str | Path) -> Any:
    out = map_path.with_suffix(".html")
    return cli("view", map_path, "-o", out, "--overwrite", *args)


def page_data(page: Path) -> dict[str, Any]:
    """The data block of a written page (strict JSON: no NaN or infinity)."""
    text = re.search(r'<script type="application/json" id="gg-data">(.*?)</script>',
                     page.read_text(), re.DOTALL).group(1)
    return json.loads(text, parse_constant=lambda name: pytest.fail(f"{name} in the page"))


def warnings(stderr: str) -> list[str]:
    assert "Traceback" not in stderr, stderr
    return [line for line in stderr.splitlines() if "warning:" in line]


def _set(layer: str, column: str, values: list[Any]) -> Callable[[dict[str, Any]], None]:
    def edit(layers: dict[str, Any]) -> None:
        layers[layer][column] = values
    return edit


def _geometry(layer: str, shapes: list[Any]) -> Callable[[dict[str, Any]], None]:
    def edit(layers: dict[str, Any]) -> None:
        layers[layer] = layers[layer].set_geometry(gpd.GeoSeries(shapes, crs=CRS))
    return edit


NAN, INF = float("nan"), float("inf")
ROW_CASES = {
    "object position not finite": (
        _geometry("objects", [shapely.Point(INF, 34.15), shapely.Point(-118.14, NAN),
                              shapely.Point(LON[2], LAT[2])]),
        "objects", "position is not finite", 2),
    "object position beyond latitude": (
        _geometry("objects", [shapely.Point(LON[0], 1e308), shapely.Point(LON[1], LAT[1]),
                              shapely.Point(LON[2], LAT[2])]),
        "objects", "position is not a latitude/longitude", 1),
    "object polygon": (
        _geometry("objects", [shapely.Point(LON[0], LAT[0]).buffer(1e-4),
                              shapely.Point(LON[1], LAT[1]), shapely.Point(LON[2], LAT[2])]),
        "objects", "geometry is a Polygon, not a point", 1),
    "object score text": (_set("objects", "score", ["high", "0.5", "0.1"]),
                          "objects", "score is not a finite number", 1),
    "object score nan": (_set("objects", "score", [NAN, INF, 0.1]),
                         "objects", "score is not a finite number", 2),
    "object id text": (_set("objects", "id", ["zero", "1", "2"]),
                       "objects", "id is not an integer", 1),
    "object id repeated": (_set("objects", "id", [4, 4, 5]),
                           "objects", "id repeats an earlier object's", 1),
    "camera position not finite": (
        _geometry("cameras", [shapely.Point(NAN, 34.15), shapely.Point(-INF, 34.15),
                              shapely.Point(LON[2], LAT[2])]),
        "cameras", "position is not finite", 2),
    "camera line": (
        _geometry("cameras", [shapely.LineString([(LON[0], LAT[0]), (LON[1], LAT[1])]),
                              shapely.Point(LON[1], LAT[1]), shapely.Point(LON[2], LAT[2])]),
        "cameras", "geometry is a LineString, not a point", 1),
    "ray object_id nan": (_set("rays", "object_id", [NAN, 1.0, 2.0]),
                          "rays", "object_id is not an integer", 1),
    "ray point": (
        _geometry("rays", [shapely.Point(LON[0], LAT[0]),
                           shapely.LineString([(LON[1], LAT[1]), (LON[1], LAT[1] + 1e-4)]),
                           shapely.LineString([(LON[2], LAT[2]), (LON[2], LAT[2] + 1e-4)])]),
        "rays", "geometry is a Point, not a line", 1),
    "detection box nan": (_set("detections", "xmin", [NAN, INF, 80.0]),
                          "detections", "box is not finite", 2),
    "detection box outside": (_set("detections", "ymin", [3000.0, 30.0, 30.0]),
                              "detections", "box is empty or reversed", 1),
    "detection object_id text": (_set("detections", "object_id", ["x", "1", "2"]),
                                 "detections", "object_id is not an integer", 1),
}


@pytest.mark.parametrize("case", sorted(ROW_CASES))
def test_rows_with_unusable_values_are_left_out_by_layer_and_reason(case, cli, tmp_path):
    edit, layer, reason, count = ROW_CASES[case]
    layers = base_layers(write_photo(tmp_path / "a.jpg"))
    edit(layers)
    res = view(cli, write_gpkg(tmp_path / "m.gpkg", layers))
    assert res.code == 0, res.stderr
    said = [w for w in warnings(res.stderr) if f"{layer}: {count} row(s) left out" in w]
    assert len(said) == 1 and f"{reason}: {count}" in said[0], res.stderr
    assert "m.gpkg" in said[0]
    data = page_data(tmp_path / "m.html")
    shown = {"objects": len(data["objects"]), "cameras": len(data["cameras"]),
             "rays": sum(len(o["rays"]) for o in data["objects"]),
             "detections": sum(len(o["thumbs"]) for o in data["objects"])}
    assert shown[layer] == 3 - count, shown
    assert f"{shown['objects']} objects, {shown['cameras']} cameras" in res.stderr


def test_a_box_that_lies_outside_its_photo_gives_no_crop(cli, tmp_path) -> None:
    layers = base_layers(write_photo(tmp_path / "a.jpg"))
    layers["detections"]["xmin"] = [500.0, 80.0, -900.0]
    layers["detections"]["xmax"] = [600.0, 120.0, -800.0]
    res = view(cli, write_gpkg(tmp_path / "m.gpkg", layers))
    assert res.code == 0, res.stderr
    assert any("detections: 2 row(s) left out (box lies outside its image: 2)" in w
               for w in warnings(res.stderr)), res.stderr
    assert [len(o["thumbs"]) for o in page_data(tmp_path / "m.html")["objects"]] == [0, 1, 0]


def test_text_headings_and_odd_attribute_types_still_show(cli, tmp_path) -> None:
    layers = base_layers(write_photo(tmp_path / "a.jpg"))
    layers["cameras"]["heading"] = ["north", "90", None]
    layers["objects"]["when"] = pd.to_datetime(["2024-01-01"] * 3)
    layers["objects"]["big"] = [2 ** 62, -1, 0]
    layers["objects"]["ratio"] = [INF, NAN, 0.5]
    res = view(cli, write_gpkg(tmp_path / "m.gpkg", layers))
    assert res.code == 0 and not warnings(res.stderr), res.stderr
    data = page_data(tmp_path / "m.html")
    assert [c["heading"] for c in data["cameras"]] == [None, 90.0, None]
    assert [o["attributes"]["ratio"] for o in data["objects"]] == [None, None, 0.5]
    assert data["objects"][0]["attributes"]["big"] == 2 ** 62


@pytest.mark.parametrize("kind", ["positions", "polygons", "scores"])
def test_a_map_whose_objects_are_all_unusable_is_refused_in_one_line(kind, cli, tmp_path):
    layers = base_layers(write_photo(tmp_path / "a.jpg"))
    if kind == "positions":
        _geometry("objects", [shapely.Point(NAN, 1.0)] * 3)(layers)
    elif kind == "polygons":
        _geometry("objects", [shapely.box(0, 0, 1, 1)] * 3)(layers)
    else:
        _set("objects", "score", ["a", "b", "c"])(layers)
    res = view(cli, write_gpkg(tmp_path / "m.gpkg", layers))
    assert res.code == 1
    error = assert_one_line(res.stderr, "m.gpkg", "no object can be shown", "3 row(s)")
    assert "Traceback" not in res.stderr and not (tmp_path / "m.html").exists(), error


def test_empty_layers_and_missing_columns_give_a_page_or_one_line(cli, tmp_path) -> None:
    layers = base_layers(write_photo(tmp_path / "a.jpg"))
    empty = {name: frame.iloc[0:0] for name, frame in layers.items()}
    res = view(cli, write_gpkg(tmp_path / "empty.gpkg", empty))
    assert res.code == 0 and "0 objects, 0 cameras" in res.stderr, res.stderr
    bare = base_layers(tmp_path / "a.jpg")
    bare["objects"] = bare["objects"][["geometry", "score"]]
    bare["detections"] = bare["detections"].drop(columns=["xmin", "image_path"])
    bare["cameras"] = bare["cameras"][["geometry"]]
    bare["rays"] = bare["rays"].drop(columns=["object_id"])
    res = view(cli, write_gpkg(tmp_path / "bare.gpkg", bare))
    assert res.code == 0, res.stderr
    said = warnings(res.stderr)
    assert any("has no xmin column(s)" in w for w in said), said
    assert any("rays: 3 row(s) left out (no object_id column: 3)" in w for w in said), said
    assert [o["id"] for o in page_data(tmp_path / "bare.html")["objects"]] == [0, 1, 2]
    noscore = base_layers(tmp_path / "a.jpg")
    noscore["objects"] = noscore["objects"].drop(columns=["score"])
    res = view(cli, write_gpkg(tmp_path / "noscore.gpkg", noscore))
    assert res.code == 1
    assert_one_line(res.stderr, "noscore.gpkg", "no 'score' column")


def test_a_layer_without_geometry_is_left_out_or_refused(cli, tmp_path) -> None:
    layers = base_layers(write_photo(tmp_path / "a.jpg"))
    layers["cameras"] = pd.DataFrame(layers["cameras"].drop(columns="geometry"))
    res = view(cli, write_gpkg(tmp_path / "m.gpkg", layers))
    assert res.code == 0 and any("cameras layer has no geometry" in w
                                 for w in warnings(res.stderr)), res.stderr
    layers["objects"] = pd.DataFrame(layers["objects"].drop(columns="geometry"))
    res = view(cli, write_gpkg(tmp_path / "n.gpkg", layers))
    assert res.code == 1
    assert_one_line(res.stderr, "n.gpkg", "objects layer has no geometry")


def test_a_projected_layer_is_shown_in_latitude_longitude(cli, tmp_path) -> None:
    layers = base_layers(write_photo(tmp_path / "a.jpg"))
    layers["objects"] = layers["objects"].to_crs("EPSG:32611")  # UTM metres
    res = view(cli, write_gpkg(tmp_path / "m.gpkg", layers))
    assert res.code == 0 and not warnings(res.stderr), res.stderr
    objects = page_data(tmp_path / "m.html")["objects"]
    assert np.allclose([o["lat"] for o in objects], LAT, atol=1e-7)
    assert np.allclose([o["lon"] for o in objects], LON, atol=1e-7)


# --- photos in --images ------------------------------------------------------------------

GREEN, RED = (40, 200, 40), (40, 40, 220)  # BGR


def _two_photo_map(tmp_path: Path, recorded: list[str], ids: list[str]) -> Path:
    layers = base_layers("unused")
    layers["detections"]["image"] = ids + [ids[-1]]
    layers["detections"]["image_path"] = recorded + [recorded[-1]]
    return write_gpkg(tmp_path / "m.gpkg", layers)


def _crop_colours(page: Path) -> list[str]:
    colours = []
    for obj in page_data(page)["objects"]:
        for thumb in obj["thumbs"]:
            crop = cv2.imdecode(np.frombuffer(base64.b64decode(thumb["jpeg"]), np.uint8),
                                cv2.IMREAD_COLOR)
            b, g, r = crop[crop.shape[0] // 2, crop.shape[1] // 2]
            colours.append("green" if g > r else "red")
    return colours


def test_photos_in_subfolders_are_matched_on_the_path_the_map_records(cli, tmp_path):
    photos = tmp_path / "moved"
    write_photo(photos / "a" / "img0.jpg", GREEN)
    write_photo(photos / "b" / "img0.jpg", RED)
    gone = tmp_path / "gone" / "city"
    # Object 0 was seen in a/img0, objects 1 and 2 in b/img0, both photos since moved.
    path = _two_photo_map(tmp_path, [str(gone / "a" / "img0.jpg"), str(gone / "b" / "img0.jpg")],
                          ["a/img0", "b/img0"])
    res = view(cli, path, "--images", photos)
    assert res.code == 0 and not warnings(res.stderr), res.stderr
    assert _crop_colours(tmp_path / "m.html") == ["green", "red", "red"]
    # By image id alone (no recorded path): the id is the photo's path without suffix.
    path = _two_photo_map(tmp_path, ["", ""], ["a/img0", "b/img0"])
    res = view(cli, path, "--images", photos)
    assert res.code == 0, res.stderr
    assert _crop_colours(tmp_path / "m.html") == ["green", "red", "red"]


@pytest.mark.parametrize("layout", ["shared name", "flattened"])
def test_a_photo_name_that_two_photos_could_share_is_refused(layout, cli, tmp_path):
    photos = tmp_path / "moved"
    if layout == "shared name":
        # The map knows only a bare name; two folders under --images hold it.
        write_photo(photos / "a" / "img0.jpg", GREEN)
        write_photo(photos / "b" / "img0.jpg", RED)
        path = _two_photo_map(tmp_path, ["/gone/img0.jpg", "/gone/img0.jpg"],
                              ["img0", "img0"])
        wanted = ["'/gone/img0.jpg'", "a/img0.jpg", "b/img0.jpg"]
    else:
        # Two photos of the map, one file of that name under --images.
        write_photo(photos / "img0.jpg", GREEN)
        path = _two_photo_map(tmp_path, ["/gone/a/img0.jpg", "/gone/b/img0.jpg"],
                              ["a/img0", "b/img0"])
        wanted = ["'/gone/a/img0.jpg'", "'/gone/b/img0.jpg'", "name alone"]
    res = view(cli, path, "--images", photos)
    assert res.code == 1
    assert_one_line(res.stderr, str(photos), *wanted)
    assert not (tmp_path / "m.html").exists()


def test_a_file_name_with_markup_characters_is_reported_as_it_is(cli, tmp_path) -> None:
    layers = base_layers(str(tmp_path / "[/x] [bold]gone.jpg"))
    res = view(cli, write_gpkg(tmp_path / "m.gpkg", layers))
    assert res.code == 0, res.stderr
    assert any("[/x] [bold]gone.jpg: not found" in w for w in warnings(res.stderr))


# --- fuzz ------------------------------------------------------------------------------

ODD_VALUES = [NAN, INF, -INF, 1e308, -1e308, 2 ** 63 - 1, -1, 0, "", "nan", "inf", "x",
              "1e999", "<b>", "[/x]", None, True]
with np.errstate(invalid="ignore"):  # the NaN vertex is the point
    SHAPES = [shapely.Point(NAN, NAN), shapely.Point(INF, 0), shapely.Point(0, 1e308),
              shapely.Point(), shapely.LineString(), shapely.box(0, 0, 1, 1),
              shapely.MultiPoint([(0, 0), (1, 1)]), shapely.LineString([(0, 0), (NAN, 1)]),
              shapely.GeometryCollection([shapely.Point(0, 0)]),
              shapely.Point(LON[0], LAT[0]), None]


def mutate_layers(layers: dict[str, Any], rng: random.Random) -> None:
    """Two to six edits, half of them to the objects: a column's type or cells, a column
    dropped, a layer emptied or gone, or geometries of another kind."""
    for _ in range(rng.randint(2, 6)):
        name = "objects" if rng.random() < 0.5 else rng.choice(sorted(layers))
        frame = layers[name]
        columns = [c for c in frame.columns if c != "geometry"]
        op = rng.random()
        if op < 0.3 and columns:
            column = rng.choice(columns)
            values = list(frame[column])
            for _ in range(rng.randint(1, len(values) or 1)):
                if values:
                    values[rng.randrange(len(values))] = rng.choice(ODD_VALUES)
            frame[column] = pd.Series(values, index=frame.index, dtype=object) \
                .map(lambda v: v if v is None or isinstance(v, (float, str)) else str(v)) \
                if rng.random() < 0.5 else [str(v) for v in values]
        elif op < 0.45 and columns:
            layers[name] = frame.drop(columns=[rng.choice(columns)])
        elif op < 0.55:
            layers[name] = frame.iloc[0:0]
        elif op < 0.6 and name != "objects":
            del layers[name]
        else:
            shapes = list(frame.geometry)
            for _ in range(rng.randint(1, 3)):
                if shapes:
                    shapes[rng.randrange(len(shapes))] = rng.choice(SHAPES)
            layers[name] = frame.set_geometry(gpd.GeoSeries(shapes, index=frame.index,
                                                            crs=CRS))


def test_mutated_map_geopackages_give_a_page_or_one_line(cli, tmp_path) -> None:
    photo = write_photo(tmp_path / "a.jpg")
    rng = random.Random(SEED)
    outcomes: dict[int, int] = {}
    for i in range(N):
        layers = base_layers(photo)
        mutate_layers(layers, rng)
        path = tmp_path / f"mutant{i}.gpkg"
        try:
            write_gpkg(path, layers)
        except Exception:  # a mutant GDAL itself cannot store is no test of the reader
            continue
        res = view(cli, path)
        assert "Traceback" not in res.stderr, (i, res.stderr)
        assert res.code in (0, 1), (i, res.code, res.stderr)
        if res.code == 1:
            assert_one_line(res.stderr, path.name)
        else:
            data = page_data(path.with_suffix(".html"))
            assert all(isinstance(o["id"], int) for o in data["objects"]), i
        outcomes[res.code] = outcomes.get(res.code, 0) + 1
    assert outcomes.get(0, 0) > 0 and sum(outcomes.values()) >= N // 2, outcomes
