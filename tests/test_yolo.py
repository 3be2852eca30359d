"""YOLO exports: normalised boxes to pixels, names files, polygons, splits, bad lines, CLI."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
from PIL import Image
from PIL.TiffImagePlugin import IFDRational as R
from test_exif import BASE_GPS, BASE_LAT, BASE_LON, write_photo

from geograph_cli.data.index import PreparedDataset
from geograph_cli.data.prepare import detect_format
from geograph_cli.data.yolo import label_path, read_class_names, read_yolo
from geograph_cli.errors import DataError

W, H = 200, 100  # every test image
HEADED_GPS = {**BASE_GPS, 0x10: "T", 0x11: R(45)}


def yolo_line(cls: int, x1: float, y1: float, x2: float, y2: float) -> str:
    """A pixel box xyxy of a W x H image as a normalised YOLO line."""
    return f"{cls} {(x1 + x2) / 2 / W:.6f} {(y1 + y2) / 2 / H:.6f} {(x2 - x1) / W:.6f} " \
           f"{(y2 - y1) / H:.6f}"


def export(root: Path, images: dict[str, list[str] | None], names: str = "tree\nsign\n",
           names_file: str = "classes.txt", poses: bool = True) -> Path:
    """A YOLO export: each image path -> its label lines (None: no label file).

    The label file follows the Ultralytics rule; poses.csv gives every image a pose
    unless poses is False (then the photos carry EXIF GPS and heading).
    """
    root.mkdir(parents=True, exist_ok=True)
    rows = ["image,lat,lon,heading"]
    for k, (rel, lines) in enumerate(images.items()):
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if poses:
            Image.new("RGB", (W, H), (90, 120, 60)).save(path)
            rows.append(f"{rel},{34.1 + k * 1e-4},-118.1,{10 * k}")
        else:
            write_photo(path, gps=HEADED_GPS, size=(W, H))
        if lines is not None:
            label = root / label_path(Path(rel))
            label.parent.mkdir(parents=True, exist_ok=True)
            label.write_text("".join(f"{line}\n" for line in lines))
    if poses:
        (root / "poses.csv").write_text("\n".join(rows) + "\n")
    (root / names_file).write_text(names)
    return root


def boxes(records, image_id: str) -> list[tuple[str, tuple[float, ...]]]:
    return [(a.class_name, a.box) for a in records.annotations if a.image_id == image_id]


def reasons(records) -> Counter[str]:
    return Counter(item.reason.split(": ", 1)[0] for item in records.skipped)


def test_boxes_round_trip_from_normalised_to_pixels(tmp_path: Path) -> None:
    truth = [(0, 20.0, 10.0, 60.0, 90.0), (1, 150.0, 0.0, 200.0, 25.0)]
    src = export(tmp_path, {"images/train/a.jpg": [yolo_line(*t) for t in truth]})
    records = read_yolo(src)
    got = boxes(records, "train/a")
    assert [name for name, _ in got] == ["tree", "sign"]
    for (_, box), (_, *xyxy) in zip(got, truth, strict=True):
        assert box == pytest.approx(xyxy, abs=1e-3)
    assert records.scenes == [] and records.skipped == []
    camera = records.cameras[0]
    assert camera.image_path == str(src / "images/train/a.jpg") and camera.split == "train"


@pytest.mark.parametrize("names_file, names", [
    ("classes.txt", "tree\nsign\n\n"),
    ("data.yaml", "path: .\ntrain: images/train\nnames: [tree, sign]\nnc: 2\n"),
    ("data.yaml", "names:\n  - tree\n  - sign\n"),
    ("data.yaml", "names:\n  0: tree\n  1: sign\n"),
    ("data.yaml", "names:\n  '1': sign\n  '0': tree\n"),
])
def test_class_names_from_classes_txt_and_both_data_yaml_forms(
        tmp_path: Path, names_file: str, names: str) -> None:
    src = export(tmp_path, {"images/a.jpg": ["1 0.5 0.5 0.2 0.2", "0 0.5 0.5 0.4 0.4"]},
                 names=names, names_file=names_file)
    assert read_class_names(src) == (["tree", "sign"], src / names_file)
    assert [a.class_name for a in read_yolo(src).annotations] == ["sign", "tree"]


def test_polygon_lines_give_their_bounding_box(tmp_path: Path) -> None:
    triangle = "0 0.1 0.2 0.4 0.9 0.25 0.5"
    rotated_box = "1 0.5 0.1 0.9 0.5 0.5 0.9 0.1 0.5"  # an OBB line: 4 corners
    src = export(tmp_path, {"images/a.jpg": [triangle, rotated_box]})
    got = boxes(read_yolo(src), "a")
    assert got[0][0] == "tree" and got[0][1] == pytest.approx((20, 20, 80, 90))
    assert got[1][0] == "sign" and got[1][1] == pytest.approx((20, 10, 180, 90))


def test_images_without_or_with_empty_label_files_have_no_objects(tmp_path: Path) -> None:
    src = export(tmp_path, {"images/a.jpg": ["0 0.5 0.5 0.2 0.2"], "images/b.jpg": None,
                            "images/c.jpg": []})
    records = read_yolo(src)
    assert sorted(c.image_id for c in records.cameras) == ["a", "b", "c"]
    assert [a.image_id for a in records.annotations] == ["a"]
    assert records.skipped == []
    assert any("2 label file(s) read, 2 image(s) without objects" in n for n in records.notes)


def test_roboflow_layout_splits_from_the_path_valid_is_val(tmp_path: Path) -> None:
    src = export(tmp_path, {"train/images/a.jpg": ["0 0.5 0.5 0.2 0.2"],
                            "valid/images/b.jpg": ["1 0.5 0.5 0.2 0.2"],
                            "test/images/c.jpg": None},
                 names="names: ['tree', 'sign']\n", names_file="data.yaml")
    records = read_yolo(src)
    assert {c.image_id: c.split for c in records.cameras} == {
        "train/a": "train", "valid/b": "val", "test/c": "test"}
    assert boxes(records, "valid/b")[0][0] == "sign"
    assert detect_format(src) == "yolo"


def test_sidecar_split_column_wins_over_the_path(tmp_path: Path) -> None:
    src = export(tmp_path, {"images/train/a.jpg": None, "images/train/b.jpg": None})
    (src / "poses.csv").write_text("image,lat,lon,heading,split\n"
                                   "a.jpg,34.1,-118.1,0,valid\nb.jpg,34.1,-118.2,0,\n")
    assert {c.image_id: c.split for c in read_yolo(src).cameras} == {
        "train/a": "val", "train/b": "train"}


def test_images_directly_in_src_with_labels_beside(tmp_path: Path) -> None:
    src = export(tmp_path, {"a.jpg": ["0 0.5 0.5 0.2 0.2"], "val/b.jpg": ["1 0.5 0.5 0.1 0.1"]})
    assert (src / "labels" / "val" / "b.txt").is_file()
    records = read_yolo(src)
    assert {c.image_id: c.split for c in records.cameras} == {"a": "", "val/b": "val"}
    assert [a.class_name for a in records.annotations] == ["tree", "sign"]
    assert detect_format(src) == "yolo"


def test_every_bad_line_is_skipped_and_counted_with_its_file_and_line(tmp_path: Path) -> None:
    lines = [
        "0 0.5 0.5 0.2 0.2",      # 1: good
        "0 0.5 abc 0.2 0.2",      # 2: not a number
        "0 0.5 nan 0.2 0.2",      # 3: not a number
        "0 1.2 0.5 0.2 0.2",      # 4: box outside image (a value)
        "0 0.95 0.5 0.3 0.2",     # 5: box outside image (an edge)
        "0 0.5 0.5 0.0 0.2",      # 6: zero-size box
        "0 0.2 0.2 0.2 0.2 0.2 0.2",  # 7: zero-size box (a polygon of one point)
        "7 0.5 0.5 0.2 0.2",      # 8: unknown class
        "-1 0.5 0.5 0.2 0.2",     # 9: unknown class
        "0.5 0.5 0.5 0.2 0.2",    # 10: unknown class
        "0 0.5 0.5 0.2",          # 11: bad label line
        "0 0.1 0.1 0.2 0.2 0.3",  # 12: bad label line (odd polygon)
        "",                       # 13: blank, ignored
        "1 0.999 0.5 0.008 0.2",  # 14: within the tolerance: kept, clipped
    ]
    src = export(tmp_path, {"images/a.jpg": lines})
    records = read_yolo(src)
    assert reasons(records) == {"not a number": 2, "box outside image": 2, "zero-size box": 2,
                                "unknown class": 3, "bad label line": 2}
    label = src / "labels" / "a.txt"
    assert [item.path for item in records.skipped] == [
        f"{label}:{n}" for n in (2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12)]
    got = boxes(records, "a")
    assert len(got) == 2 and got[1][1][2] == pytest.approx(W)


def test_strict_stops_at_the_first_bad_line(tmp_path: Path) -> None:
    src = export(tmp_path, {"images/a.jpg": ["0 0.5 0.5 0.2 0.2", "3 0.5 0.5 0.2 0.2",
                                             "0 x 0.5 0.2 0.2"]})
    with pytest.raises(DataError) as info:
        read_yolo(src, strict=True)
    assert str(info.value).startswith(f"{src / 'labels' / 'a.txt'}:2: unknown class: 3")


def test_label_files_without_an_image_are_skipped_and_counted(tmp_path: Path) -> None:
    src = export(tmp_path, {"images/train/a.jpg": None})
    (src / "labels" / "train").mkdir(parents=True)
    (src / "labels" / "train" / "ghost.txt").write_text("0 0.5 0.5 0.2 0.2\n")
    Image.new("RGB", (W, H)).save(src / "images" / "train" / "w.webp")
    (src / "labels" / "train" / "w.txt").write_text("0 0.5 0.5 0.2 0.2\n")
    records = read_yolo(src)
    assert [c.image_id for c in records.cameras] == ["train/a"]
    skipped = {Path(item.path).name: item.reason for item in records.skipped}
    assert skipped["ghost.txt"].startswith("label without image: no images/train/ghost.jpg")
    assert skipped["w.txt"].startswith("image format not read: w.webp")


def test_unreadable_or_escaping_label_files_skip_their_image(tmp_path: Path) -> None:
    src = export(tmp_path / "src", {"images/a.jpg": None, "images/b.jpg": None,
                                    "images/c.jpg": ["0 0.5 0.5 0.2 0.2"]})
    (src / "labels" / "a.txt").write_bytes(b"0 0.5 0.5 0.2 0.2\n\xff\xfe\n")
    outside = tmp_path / "elsewhere.txt"
    outside.write_text("0 0.5 0.5 0.2 0.2\n")
    (src / "labels" / "b.txt").symlink_to(outside)
    records = read_yolo(src)
    assert [c.image_id for c in records.cameras] == ["c"]
    skipped = {Path(item.path).name: item.reason for item in records.skipped}
    assert skipped["a.txt"] == "bad label file: not UTF-8 text"
    assert skipped["b.txt"].startswith("bad label file: path outside dataset")


def test_poses_from_exif_when_there_is_no_sidecar(tmp_path: Path) -> None:
    src = export(tmp_path, {"images/a.jpg": ["0 0.5 0.5 0.2 0.2"], "images/b.jpg": None},
                 poses=False)
    Image.new("RGB", (W, H)).save(src / "images" / "bare.jpg")  # no EXIF: no pose
    records = read_yolo(src)
    assert [c.image_id for c in records.cameras] == ["a", "b"]
    a = records.cameras[0]
    assert (a.lat, a.lon, a.heading_deg) == pytest.approx((BASE_LAT, BASE_LON, 45.0))
    assert reasons(records) == {"no pose": 1}
    with pytest.raises(DataError, match="no pose"):
        read_yolo(src, strict=True)


def test_a_labelled_photo_turned_by_exif_orientation_is_skipped(tmp_path: Path) -> None:
    src = export(tmp_path, {"images/a.jpg": None, "images/b.jpg": None})
    write_photo(src / "images" / "a.jpg", ifd0={0x0112: 6}, size=(W, H))
    (src / "labels").mkdir()
    (src / "labels" / "a.txt").write_text("0 0.5 0.5 0.2 0.2\n")
    records = read_yolo(src)
    assert [c.image_id for c in records.cameras] == ["b"]
    assert records.skipped[0].reason.startswith("rotated image: EXIF Orientation 6")


@pytest.mark.parametrize("names_file, names, message", [
    ("classes.txt", "tree\n\nsign\n", "line 2 is empty: class 1 has no name"),
    ("classes.txt", "\n", "no class names"),
    ("data.yaml", "names: {0: tree, 2: sign}\n", "class 1 has no name"),
    ("data.yaml", "names: [tree, null]\n", "class 1 has no name"),
    ("data.yaml", "names: [tree]\nnc: 2\n", "nc: 2 but names: gives 1"),
    ("data.yaml", "names: {zero: tree}\n", "is not a class index"),
    ("data.yaml", "train: images\n", "no 'names:'"),
    ("data.yaml", "names: [tree\n", "does not parse as YAML"),
    ("data.yaml", "names: !!python/object/apply:os.getcwd []\n", "does not parse as YAML"),
])
def test_missing_or_incomplete_class_names_are_refused(
        tmp_path: Path, names_file: str, names: str, message: str) -> None:
    src = export(tmp_path, {"images/a.jpg": ["0 0.5 0.5 0.2 0.2"]}, names=names,
                 names_file=names_file)
    with pytest.raises(DataError, match=message) as info:
        read_yolo(src)
    assert info.value.path == str(src / names_file)


def test_names_files_that_disagree_or_are_absent_are_refused(tmp_path: Path) -> None:
    src = export(tmp_path, {"images/a.jpg": ["0 0.5 0.5 0.2 0.2"]})
    (src / "data.yaml").write_text("names: [sign, tree]\n")
    with pytest.raises(DataError, match="differ from those of classes.txt"):
        read_yolo(src)
    (src / "data.yaml").unlink()
    (src / "classes.txt").unlink()
    with pytest.raises(DataError, match="no class names: expected classes.txt or data.yaml"):
        read_yolo(src)


def test_auto_detection_needs_labels_and_a_names_file(tmp_path: Path) -> None:
    src = export(tmp_path / "yolo", {"images/a.jpg": ["0 0.5 0.5 0.2 0.2"]})
    assert detect_format(src) == "yolo"
    (src / "classes.txt").unlink()
    assert detect_format(src) == "folder"  # images without class names: a photo folder
    labelless = export(tmp_path / "plain", {"images/a.jpg": None})
    assert detect_format(labelless) == "folder"


def test_cli_prepare_writes_the_annotations_to_the_index(tmp_path: Path, cli) -> None:
    src = export(tmp_path / "export", {
        "images/train/a.jpg": [yolo_line(0, 20, 10, 60, 90), "0 0.5 bad 0.1 0.1"],
        "images/val/b.jpg": [yolo_line(1, 100, 50, 150, 100)],
        "images/val/c.jpg": None,
    }, names="names:\n  0: tree\n  1: sign\n", names_file="data.yaml")
    res = cli("prepare", src, "--out", tmp_path / "data")
    assert res.code == 0, res.stderr
    assert "(yolo)" in res.stdout and "skipped: not a number" in res.stdout
    assert "a.txt:2: not a number" in res.stderr
    ds = PreparedDataset.open(tmp_path / "data")
    assert ds.meta["source_format"] == "yolo" and ds.classes == ["sign", "tree"]
    assert {i: c.split for i, c in ds.cameras.items()} == {
        "train/a": "train", "val/b": "val", "val/c": "val"}
    assert [(a.class_name, a.box) for a in ds.annotations["train/a"]] == [
        ("tree", pytest.approx((20, 10, 60, 90), abs=1e-3))]
    assert [(a.class_name, a.box) for a in ds.annotations["val/b"]] == [
        ("sign", pytest.approx((100, 50, 150, 100), abs=1e-3))]
    assert ds.annotations["val/c"] == [] and ds.scenes == []
    res = cli("group", tmp_path / "data", "--radius", "50", "--views", "2")
    assert res.code == 0, res.stderr


def test_cli_strict_and_missing_names_exit_1_with_one_line(tmp_path: Path, cli) -> None:
    src = export(tmp_path / "export", {"images/a.jpg": ["0 0.5 0.5 0.2 0.2", "5 0.5 0.5 0.1 0.1"]})
    res = cli("prepare", src, "--out", tmp_path / "data", "--strict", "--format", "yolo")
    assert res.code == 1 and "a.txt:2: unknown class" in res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "data").exists()
    (src / "classes.txt").write_text("tree\n\nsign\n")
    res = cli("prepare", src, "--out", tmp_path / "data", "--format", "yolo")
    assert res.code == 1 and "classes.txt" in res.stderr and "class 1 has no name" in res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    res = cli("prepare", src, "--out", src / "data", "--format", "yolo")
    assert res.code == 2 and "inside SRC" in res.stderr
