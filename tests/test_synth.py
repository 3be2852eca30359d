"""Properties of the synthetic city: geometry agrees with the conventions, files follow
briefs/layout.md, ground truth matches the pixels, noise has the requested spread."""

from __future__ import annotations

import csv
import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geograph_cli.geometry import (
    Equirectangular,
    LocalFrame,
    Pinhole,
    box_ground_point,
    local_to_pixel,
    pixel_to_local,
)
from geograph_cli.synth import Renderer, SynthConfig, build_city, generate_city
from geograph_cli.synth.city import (
    LANE_OFFSET_M,
    CameraPose,
    Facades,
    Street,
    sign_parts,
    split_scenes,
    tree_parts,
)
from geograph_cli.synth.city import CityObject as Obj

W, H = 512, 256


def _pano_config(**kw) -> SynthConfig:
    base = dict(cameras=16, width=W, height=H, seed=3, val_fraction=0.25, test_fraction=0.25,
                distractor_fraction=0.2)
    base.update(kw)
    return SynthConfig(**base)


@pytest.fixture(scope="module")
def pano(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "city"
    generate_city(_pano_config(), out)
    return out


@pytest.fixture(scope="module")
def dashcam(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "dash"
    generate_city(SynthConfig(kind="dashcam", cameras=12, width=640, height=360, seed=5,
                              sign_density=8.0, distractor_fraction=0.25), out)
    return out


def _read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _xml_views(root: Path) -> dict[str, ET.Element]:
    return {p.stem: ET.parse(p).getroot() for p in sorted((root / "Annotations").glob("*.xml"))}


def _box(obj: ET.Element) -> tuple[float, ...]:
    return tuple(float(obj.find(f"bndbox/{k}").text) for k in ("xmin", "ymin", "xmax", "ymax"))


def _frame(root: Path) -> LocalFrame:
    return LocalFrame(*json.loads((root / "synth.json").read_text())["parameters"]["origin"])


# -- layout -----------------------------------------------------------------------------


def test_panorama_layout_follows_the_contract(pano: Path) -> None:
    views = _xml_views(pano)
    images = sorted(p.stem for p in (pano / "Images").glob("*.jpg"))
    assert sorted(views) == images and len(images) == 16
    assert all(i.endswith("_z2") for i in images)
    split_ids = {s: (pano / "ImageSets/Main" / f"{s}.txt").read_text().split()
                 for s in ("train", "val", "test")}
    assert sum(map(len, split_ids.values())) == 16
    assert {i for ids in split_ids.values() for i in ids} == set(images)
    assert [len(split_ids[s]) for s in ("train", "val", "test")] == [8, 4, 4]
    for image_id, root in views.items():
        assert root.findtext("filename") == f"{image_id}.jpg"
        lat, lon = (float(v) for v in root.findtext("panocoords").split(","))
        assert abs(lat - 34.1478) < 0.05 and abs(lon + 118.1445) < 0.05
        assert 0.0 <= float(root.findtext("yaw")) < 360.0
        # the real tool's swap: <width> holds the height
        assert (root.findtext("size/width"), root.findtext("size/height")) == (str(H), str(W))
        img = cv2.imread(str(pano / "Images" / f"{image_id}.jpg"))
        assert img.shape == (H, W, 3)
        for obj in root.findall("object"):
            assert obj.findtext("name") == "tree"
            assert obj.findtext("difficult") in ("0", "1")
            has_id = obj.find("ID") is not None
            assert (obj.findtext("location") != "None") == has_id
    objects = _read_csv(pano / "truth/objects.csv")
    assert list(objects[0]) == ["instance_id", "class_name", "lat", "lon", "labelled", "species",
                                "height_m"]
    labelled = [o for o in objects if o["labelled"] == "1"]
    assert len({o["instance_id"] for o in labelled}) == len(labelled)
    assert "99" not in {o["instance_id"] for o in labelled}
    assert abs((len(objects) - len(labelled)) / len(objects) - 0.2) < 0.05
    assert list(_read_csv(pano / "truth/cameras.csv")[0]) == ["image_id", "lat", "lon",
                                                              "heading_deg"]
    meta = json.loads((pano / "synth.json").read_text())
    assert meta["seed"] == 3 and meta["parameters"]["cameras"] == 16 and meta["geograph_version"]


def test_boxes_lie_inside_the_image_with_positive_area(pano: Path) -> None:
    n = 0
    for root in _xml_views(pano).values():
        for obj in root.findall("object"):
            x0, y0, x1, y1 = _box(obj)
            assert 0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H
            assert x1 - x0 >= 8 and y1 - y0 >= 8
            n += 1
    assert n > 50


def test_box_bottom_centre_is_the_projected_true_ground_point(pano: Path) -> None:
    frame = _frame(pano)
    cams = {r["image_id"]: r for r in _read_csv(pano / "truth/cameras.csv")}
    truth = {int(r["instance_id"]): r for r in _read_csv(pano / "truth/objects.csv")
             if r["labelled"] == "1"}
    camera = Equirectangular(W, H)
    dx, dy, ratio = [], [], []
    for image_id, root in _xml_views(pano).items():
        cam = cams[image_id]
        ce, cn = frame.to_local(float(cam["lat"]), float(cam["lon"]))
        for obj in root.findall("object"):
            if obj.findtext("difficult") == "1" or obj.find("ID") is None:
                continue
            t = truth[int(obj.findtext("ID"))]
            oe, on = frame.to_local(float(t["lat"]), float(t["lon"]))
            gx, gy = local_to_pixel(camera, float(cam["heading_deg"]), oe - ce, on - cn)
            x0, _, x1, y1 = _box(obj)
            dx.append((x0 + x1) / 2 - gx)
            dy.append(y1 - gy)
            assert x0 <= gx <= x1
            # Flat-ground range from the box's contact point (half a pixel above y1).
            bx, by = box_ground_point(np.array([[x0, 0.0, x1, y1]]))
            rng = pixel_to_local(camera, float(cam["heading_deg"]), bx, by)[3][0]
            ratio.append(rng / math.hypot(oe - ce, on - cn))
    dy = np.asarray(dy)
    # The ground point lies inside the box's lowest pixel row: the lower edge y1 is
    # half a pixel below it on average (what box_ground_point takes off).
    assert 0.3 <= dy.mean() <= 0.7
    dx, dy = np.abs(dx), np.abs(dy)
    assert len(dx) > 30
    assert dy.max() <= 1.5
    assert np.mean(dx <= 2.0) >= 0.95
    assert abs(np.median(ratio) - 1.0) < 0.01


def test_box_pixels_are_the_object_not_the_background(pano: Path) -> None:
    config = _pano_config()
    city = build_city(config)
    renderer = Renderer(config)
    streets = {s.street_id: s for s in city.streets}
    changed = []
    for cam in city.cameras[:6]:
        empty = renderer.render(cam, streets[cam.street_id], [], city.facades[cam.street_id])
        image = cv2.imread(str(pano / "Images" / f"{cam.image_id}.jpg")).astype(int)
        root = ET.parse(pano / "Annotations" / f"{cam.image_id}.xml").getroot()
        for obj in root.findall("object"):
            if obj.findtext("difficult") == "1":
                continue
            x0, y0, x1, y1 = (int(v) for v in _box(obj))
            diff = np.abs(image[y0:y1, x0:x1] - empty.image[y0:y1, x0:x1].astype(int)).sum(2)
            changed.append(np.mean(diff > 40))
    assert len(changed) > 10
    assert min(changed) > 0.2 and np.median(changed) > 0.4


def test_labelled_trees_mid_street_are_seen_from_several_views(pano: Path) -> None:
    config = _pano_config()
    city = build_city(config)
    views: dict[int, int] = {}
    for root in _xml_views(pano).values():
        for obj in root.findall("object"):
            if obj.find("ID") is not None:
                key = int(obj.findtext("ID"))
                views[key] = views.get(key, 0) + 1
    checked = 0
    for street in city.streets:
        cams = [c for c in city.cameras if c.street_id == street.street_id]
        if not street.is_straight or len(cams) < 8:
            continue
        lo, hi = cams[0].s_m + 15.0, cams[-1].s_m - 15.0
        for obj in city.objects_on(street.street_id):
            s, _ = street.to_street(np.array(obj.east), np.array(obj.north))
            if obj.labelled and lo <= float(s) <= hi:
                assert views.get(obj.instance_id, 0) >= 2, obj
                checked += 1
    assert checked >= 4


def test_no_object_is_seen_from_two_splits(pano: Path) -> None:
    split_of = {}
    for s in ("train", "val", "test"):
        for i in (pano / "ImageSets/Main" / f"{s}.txt").read_text().split():
            split_of[i] = s
    seen: dict[int, set[str]] = {}
    for image_id, root in _xml_views(pano).items():
        for obj in root.findall("object"):
            if obj.find("ID") is not None:
                seen.setdefault(int(obj.findtext("ID")), set()).add(split_of[image_id])
    assert seen and all(len(v) == 1 for v in seen.values())


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path: Path) -> None:
    config = SynthConfig(cameras=5, width=128, height=64, seed=11)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    generate_city(config, a)
    generate_city(config, b)
    generate_city(SynthConfig(cameras=5, width=128, height=64, seed=12), c)
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files_a == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files_a)
    jpgs = [f for f in files_a if f.suffix == ".jpg"]
    assert all((a / f).read_bytes() != (c / f).read_bytes() for f in jpgs)
    assert (a / "truth/objects.csv").read_bytes() != (c / "truth/objects.csv").read_bytes()


def test_noisy_metadata_has_the_requested_spread(tmp_path: Path) -> None:
    out = tmp_path / "noisy"
    generate_city(SynthConfig(cameras=200, width=64, height=32, seed=2, gps_noise_m=3.0,
                              heading_noise_deg=1.5), out)
    frame = _frame(out)
    cams = {r["image_id"]: r for r in _read_csv(out / "truth/cameras.csv")}
    de, dn, dh = [], [], []
    for image_id, root in _xml_views(out).items():
        lat, lon = (float(v) for v in root.findtext("panocoords").split(","))
        e, n = frame.to_local(lat, lon)
        te, tn = frame.to_local(float(cams[image_id]["lat"]), float(cams[image_id]["lon"]))
        de.append(float(e - te))
        dn.append(float(n - tn))
        dh.append((float(root.findtext("yaw")) - float(cams[image_id]["heading_deg"]) + 180) % 360
                  - 180)
    assert len(de) == 200
    for offsets, sigma in ((de, 3.0), (dn, 3.0), (dh, 1.5)):
        assert abs(np.mean(offsets)) < 0.25 * sigma
        assert 0.85 * sigma < np.std(offsets) < 1.15 * sigma


def test_zero_noise_writes_the_true_pose(tmp_path: Path) -> None:
    out = tmp_path / "exact"
    generate_city(SynthConfig(cameras=4, width=64, height=32, gps_noise_m=0.0,
                              heading_noise_deg=0.0), out)
    cams = {r["image_id"]: r for r in _read_csv(out / "truth/cameras.csv")}
    for image_id, root in _xml_views(out).items():
        lat, lon = (float(v) for v in root.findtext("panocoords").split(","))
        assert lat == pytest.approx(float(cams[image_id]["lat"]), abs=1e-8)
        assert lon == pytest.approx(float(cams[image_id]["lon"]), abs=1e-8)
        assert float(root.findtext("yaw")) == pytest.approx(float(cams[image_id]["heading_deg"]),
                                                           abs=1e-3)


# -- dashcam ----------------------------------------------------------------------------


def test_dashcam_coco_follows_the_contract(dashcam: Path) -> None:
    data = json.loads((dashcam / "annotations/instances.json").read_text())
    assert data["categories"] == [{"id": 1, "name": "sign"}]
    images = {im["id"]: im for im in data["images"]}
    assert len(images) == 12
    for im in images.values():
        assert (dashcam / "images" / im["file_name"]).is_file()
        assert (im["width"], im["height"]) == (640, 360)
        assert im["projection"]["type"] == "perspective"
        assert im["projection"]["hfov_deg"] == 90.0
        assert 0.0 <= im["projection"]["heading_deg"] < 360.0
        assert im["split"] in ("train", "val", "test")
    assert sorted(i for s in data["scenes"] for i in s["image_ids"]) == sorted(images)
    assert all(len(s["image_ids"]) <= 4 for s in data["scenes"])
    assert {im["scene_id"] for im in images.values()} == {s["id"] for s in data["scenes"]}
    assert data["annotations"], "no sign was annotated"
    keys = set()
    for ann in data["annotations"]:
        x, y, w, h = ann["bbox"]
        assert x >= 0 and y >= 0 and w > 0 and h > 0
        assert x + w <= 640 and y + h <= 360
        assert ann["area"] == pytest.approx(w * h)
        assert ann["category_id"] == 1 and ann["iscrowd"] == 0 and ann["image_id"] in images
        assert (ann["detection_key"] == 99) == (ann["obj_lat"] is None) == (ann["obj_lng"] is None)
        keys.add(ann["detection_key"])
    assert 99 in keys and len(keys) > 3
    assert len({a["id"] for a in data["annotations"]}) == len(data["annotations"])


def test_dashcam_box_bottom_centre_is_the_projected_sign_foot(dashcam: Path) -> None:
    data = json.loads((dashcam / "annotations/instances.json").read_text())
    frame = _frame(dashcam)
    cams = {r["image_id"]: r for r in _read_csv(dashcam / "truth/cameras.csv")}
    camera = Pinhole(640, 360, 90.0)
    images = {im["id"]: im for im in data["images"]}
    close = []
    for ann in data["annotations"]:
        if ann["detection_key"] == 99:
            continue
        cam = cams[Path(images[ann["image_id"]]["file_name"]).stem]
        ce, cn = frame.to_local(float(cam["lat"]), float(cam["lon"]))
        oe, on = frame.to_local(ann["obj_lat"], ann["obj_lng"])
        gx, gy = local_to_pixel(camera, float(cam["heading_deg"]), oe - ce, on - cn)
        x, y, w, h = ann["bbox"]
        close.append(abs(x + w / 2 - gx) <= 2.0 and abs(y + h - gy) <= 2.0)
    assert close and np.mean(close) >= 0.8


# -- rendering rules ----------------------------------------------------------------------


def _lone_street_renderer(kind: str = "panorama") -> tuple[Renderer, Street, CameraPose, Facades]:
    config = SynthConfig(kind=kind, cameras=4, width=W if kind == "panorama" else 320,
                         height=H if kind == "panorama" else 180)
    street = Street(0, 0.0, 0.0, 0.0, 200.0, 0.0)  # runs north along east = 0
    pose = CameraPose(0, "x", 0, 50.0, LANE_OFFSET_M, 50.0, 0.0, LANE_OFFSET_M, 50.0, 0.0,
                      "train", 1)
    empty = Facades(np.zeros((0, 4, 3)), np.zeros((0, 3), dtype=np.int32), np.zeros(0))
    return Renderer(config), street, pose, empty


def _tree(obj_id: int, east: float, north: float, species: str = "oak") -> Obj:
    parts, height = tree_parts(species, 1.0, np.random.default_rng(obj_id))
    return Obj(obj_id, "tree", east, north, 0, species, height, parts, instance_id=obj_id + 1)


def test_object_across_the_seam_is_drawn_on_both_sides_and_boxed_where_its_foot_is() -> None:
    renderer, street, pose, facades = _lone_street_renderer()
    # 2 degrees short of straight behind (clockwise): foot near column W, canopy wraps to 0
    az = math.radians(180.0 - 2.0)
    tree = _tree(0, pose.east + 9.0 * math.sin(az), pose.north + 9.0 * math.cos(az))
    view = renderer.render(pose, street, [tree], facades)
    empty = renderer.render(pose, street, [], facades)
    assert len(view.annotations) == 1
    x0, _, x1, _ = view.annotations[0].box
    gx, _ = local_to_pixel(renderer.camera, 0.0, tree.east - pose.east, tree.north - pose.north)
    assert x1 == W and x0 < gx <= x1
    diff = np.abs(view.image.astype(int) - empty.image.astype(int)).sum(2)
    assert diff[:, :5].max() > 60 and diff[:, -5:].max() > 60


def test_hidden_tree_is_not_annotated_and_the_front_one_is() -> None:
    renderer, street, pose, facades = _lone_street_renderer()
    east = pose.east + 4.0
    front = _tree(0, east, pose.north + 8.0, "oak")
    behind = _tree(1, east + 2.0, pose.north + 12.0, "cypress")
    view = renderer.render(pose, street, [front, behind], facades)
    by_obj = {a.obj.object_id: a for a in view.annotations}
    assert 0 in by_obj and not by_obj[0].difficult
    assert 1 not in by_obj or by_obj[1].difficult
    alone = renderer.render(pose, street, [behind], facades).annotations
    assert len(alone) == 1 and alone[0].visible_fraction > 0.99


def test_partly_hidden_tree_box_covers_only_its_visible_pixels() -> None:
    renderer, street, pose, facades = _lone_street_renderer()
    far = _tree(1, pose.east + 6.0, pose.north + 20.0, "oak")
    near = _tree(0, pose.east + 2.0, pose.north + 14.0, "cypress")
    full = renderer.render(pose, street, [far], facades).annotations[0]
    view = renderer.render(pose, street, [far, near], facades)
    part = next(a for a in view.annotations if a.obj is far)
    assert part.visible_fraction < full.visible_fraction
    fx0, fy0, fx1, fy1 = full.box
    px0, py0, px1, py1 = part.box
    assert fx0 <= px0 and px1 <= fx1 and fy0 <= py0 and py1 <= fy1
    assert (px1 - px0) < (fx1 - fx0) or (py1 - py0) < (fy1 - fy0)
    # one side cut off: the bottom centre left the foot, so the box is marked difficult
    assert part.difficult and not full.difficult


# -- city layout ----------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(s=st.floats(-30.0, 290.0), lateral=st.floats(-20.0, 20.0),
       heading=st.floats(0.0, 360.0), radius=st.one_of(st.just(0.0), st.floats(104.0, 300.0)),
       turn=st.sampled_from([-1.0, 1.0]))
def test_street_coordinates_round_trip(s: float, lateral: float, heading: float, radius: float,
                                       turn: float) -> None:
    # streets turn by 2.5 rad at most: 260 m at a radius of 104 m
    street = Street(0, 10.0, -5.0, heading, 260.0, 0.0 if radius == 0.0 else turn / radius)
    e, n = street.offset_point(s, lateral)
    s2, lat2 = street.to_street(np.asarray(e), np.asarray(n))
    assert float(s2) == pytest.approx(s, abs=1e-6)
    assert float(lat2) == pytest.approx(lateral, abs=1e-6)


def test_cameras_are_8_to_12_m_apart_along_straight_and_curved_streets() -> None:
    city = build_city(SynthConfig(cameras=60, width=64, height=32))
    assert {s.is_straight for s in city.streets} == {True, False}
    for street in city.streets:
        cams = [c for c in city.cameras if c.street_id == street.street_id]
        gaps = np.diff([c.s_m for c in cams])
        assert np.all((gaps >= 8.0) & (gaps <= 12.0))
        steps = np.hypot(np.diff([c.east for c in cams]), np.diff([c.north for c in cams]))
        assert np.all((steps > 7.9) & (steps <= 12.0))
        for c in cams:
            assert c.heading_deg == pytest.approx(float(street.heading_deg(c.s_m)))


def test_curb_trees_come_in_runs_of_one_species() -> None:
    city = build_city(SynthConfig(cameras=48, width=64, height=32))
    same = []
    for street in city.streets:
        for side in (1.0, -1.0):
            row = sorted((float(street.to_street(np.array(o.east), np.array(o.north))[0]),
                          o.kind_detail) for o in city.objects_on(street.street_id)
                         if np.sign(street.to_street(np.array(o.east),
                                                     np.array(o.north))[1]) == side)
            same += [a[1] == b[1] for a, b in zip(row[:-1], row[1:], strict=True)]
    assert len({o.kind_detail for o in city.objects}) >= 4
    assert 0.6 < np.mean(same) < 0.97


def test_split_scenes_are_contiguous_blocks_with_a_short_last_scene() -> None:
    scenes = split_scenes(23, 4, 0.2, 0.34)
    assert [n for _, n in scenes] == [4, 4, 4, 4, 4, 3]
    order = [s for s, _ in scenes]
    assert order == sorted(order, key=["train", "val", "test"].index)
    assert order.count("test") == 2 and order.count("val") == 1


def test_heading_convention_ahead_is_the_middle_column_east_three_quarters() -> None:
    renderer, street, pose, facades = _lone_street_renderer()  # heading 0: north
    ahead = _tree(0, pose.east, pose.north + 12.0, "cypress")
    east = _tree(1, pose.east + 12.0, pose.north, "cypress")
    view = renderer.render(pose, street, [ahead, east], facades)
    centre = {a.obj.object_id: (a.box[0] + a.box[2]) / 2 for a in view.annotations}
    assert centre[0] == pytest.approx(W / 2, abs=1.0)
    assert centre[1] == pytest.approx(3 * W / 4, abs=1.0)


def test_dashcam_sign_ahead_sits_on_the_centre_column_with_its_foot_on_the_ground() -> None:
    renderer, street, pose, facades = _lone_street_renderer("dashcam")
    parts, height = sign_parts("stop", 0.8, 2.2)
    sign = Obj(0, "sign", pose.east, pose.north + 15.0, 0, "stop", height, parts, instance_id=1)
    (ann,) = renderer.render(pose, street, [sign], facades).annotations
    gx, gy = local_to_pixel(renderer.camera, 0.0, 0.0, 15.0)
    assert (ann.box[0] + ann.box[2]) / 2 == pytest.approx(float(gx), abs=1.0)
    assert ann.box[3] == pytest.approx(float(gy), abs=1.0)
    assert float(gx) == pytest.approx(160.0)


def test_a_failed_run_leaves_the_output_as_it_was(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "world"
    out.mkdir()
    (out / "old.txt").write_text("old")
    calls = {"n": 0}
    real_render = Renderer.render

    def failing_render(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real_render(self, *args, **kwargs)

    monkeypatch.setattr(Renderer, "render", failing_render)
    with pytest.raises(KeyboardInterrupt):
        generate_city(SynthConfig(cameras=5, width=64, height=32), out, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["world"]
    assert [p.name for p in out.iterdir()] == ["old.txt"]
