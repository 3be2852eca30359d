"""A seeded mutation fuzz over every reader of untrusted files.

Seeds are the real files in ../shared/realdata (phones, action and 360 cameras, Street View
bearings; skipped where the folder is absent) and the synth outputs (Pasadena VOC XML,
COCO JSON); each reader meets a few hundred mutants of them (bytes flipped, hostile tokens
spliced in, spans cut or doubled, JSON values swapped for hostile ones). No exception may
escape except the project's own GeoGraphError. The same seed gives the same mutants, so a
failure names the reader and mutant number to reproduce it; GEOGRAPH_FUZZ_N changes how
many mutants each reader gets (default 400).
"""

from __future__ import annotations

import csv
import io
import json
import os
import pickle
import random
import shutil
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from dataset_fixtures import VocImage, coco_doc, voc_xml
from PIL import Image, PngImagePlugin

from geograph_cli.data.coco import read_coco
from geograph_cli.data.exif import read_image_metadata, read_image_pose_notes
from geograph_cli.data.folder import read_folder, read_sidecar
from geograph_cli.data.pasadena import read_pasadena, read_scene_pickle
from geograph_cli.errors import GeoGraphError
from geograph_cli.synth.config import SynthConfig
from geograph_cli.synth.generate import generate_city

try:  # the CSV readers are moving from bearings/triangulate.py to bearings/readers.py
    from geograph_cli.bearings.readers import read_bearings_csv, read_points_csv
except ImportError:
    from geograph_cli.bearings.triangulate import read_bearings_csv, read_points_csv

SEED = 14
N = int(os.environ.get("GEOGRAPH_FUZZ_N", "400"))
REALDATA = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"

TOKENS = [
    b"inf", b"-inf", b"nan", b"NaN", b"Infinity", b"-1", b"0", b"1e30", b"1e400", b"9" * 400,
    b"1" * 5000, b"-0", b"None", b"null", b"[" * 50, b"{" * 50, b"]", b"}", b"..", b"../../",
    b"/etc/passwd", b"\x00", b"\xff\xff\xff", b"\xc3\x28", b"<", b">", b"&", b"&amp;", b"&x;",
    b"<!DOCTYPE a [<!ENTITY x 'y'>]>", b'"', b"'", b",", b";", b"\t", b"\n", b"\r\n",
    b"<ID>", b"</ID>", b"encoding=\"nosuchx\"", b"\x80\x02", b"(", b"t", b"\x85" * 20,
]


def mutate(data: bytes, rng: random.Random, region: int | None = None) -> bytes:
    """One to four random edits of data; region: only the first region bytes are edited."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        if not out:
            out += rng.choice(TOKENS)
        end = max(1, min(len(out), region or len(out)))
        pos = rng.randrange(end)
        op = rng.random()
        if op < 0.3:
            for _ in range(rng.randint(1, 8)):
                out[rng.randrange(end)] = rng.randrange(256)
        elif op < 0.6:
            out[pos:pos] = rng.choice(TOKENS)
        elif op < 0.75:
            del out[pos:pos + rng.randint(1, 64)]
        elif op < 0.85:
            span = bytes(out[pos:pos + rng.randint(1, 256)])
            out[pos:pos] = span * rng.randint(1, 4)
        elif op < 0.93:
            del out[pos:]
        else:
            out[pos:pos + 4] = rng.randbytes(4)
    return bytes(out)


HOSTILE_JSON: list[Any] = [
    None, True, False, 0, -1, 2**63, 10**400, 1e308, float("inf"), float("nan"), "", "x",
    "../../outside.png", "/etc/passwd", [], {}, [[1]], {"a": [1, {"b": None}]}, [1, 2],
    "1" * 5000, -1e30,
]


def mutate_json(doc: Any, rng: random.Random) -> str:
    """The JSON text of doc with a few values swapped for hostile ones (or nested deeply)."""
    doc = json.loads(json.dumps(doc))
    nodes: list[tuple[Any, Any]] = []

    def walk(node: Any) -> None:
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for key, value in list(items):
            nodes.append((node, key))
            if isinstance(value, dict | list):
                walk(value)

    walk(doc)
    for _ in range(rng.randint(1, 5)):
        if not nodes:
            break
        parent, key = rng.choice(nodes)
        if rng.random() < 0.1:
            value: Any = 0
            for _ in range(rng.choice([10, 2000])):
                value = [value]
        else:
            value = rng.choice(HOSTILE_JSON)
        parent[key] = value
    try:
        return json.dumps(doc)
    except (RecursionError, ValueError):
        return json.dumps(None)


class Fuzz:
    """Runs a reader on mutants and collects every exception that is not a GeoGraphError."""

    def __init__(self, name: str, work: Path) -> None:
        self.name, self.work = name, work
        self.rng = random.Random(f"{SEED}-{name}")
        self.failures: list[str] = []
        self.runs = 0

    def check(self, index: int, call: Callable[[], object]) -> None:
        self.runs += 1
        try:
            call()
        except GeoGraphError:
            pass
        except Exception as exc:  # noqa: BLE001 - that is what the fuzz looks for
            where = traceback.extract_tb(exc.__traceback__)[-1]
            self.failures.append(f"{self.name} mutant {index}: {type(exc).__name__}: "
                                 f"{str(exc)[:120]} at {where.filename}:{where.lineno}")

    def done(self) -> None:
        assert self.runs >= 1
        assert not self.failures, "\n".join(self.failures[:10])


@pytest.fixture(scope="module")
def synth_dirs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("fuzz-synth")
    pano = root / "pano"
    dash = root / "dash"
    generate_city(SynthConfig(cameras=8, width=128, height=64), pano)
    generate_city(SynthConfig(kind="dashcam", cameras=8, width=128, height=72), dash)
    return {"pano": pano, "dash": dash}


def _real_files(*suffixes: str) -> list[Path]:
    if not REALDATA.is_dir():
        return []
    return sorted(p for p in REALDATA.rglob("*") if p.suffix.lower() in suffixes and p.is_file())


def _header(data: bytes) -> bytes:
    """A JPEG up to its first scan plus a little data (the reader needs only the header)."""
    sos = data.find(b"\xff\xda")
    return data if sos < 0 else data[:sos + 2048]


def test_fuzz_voc_xml(synth_dirs, tmp_path) -> None:
    seeds = [p.read_bytes() for p in sorted((synth_dirs["pano"] / "Annotations").glob("*.xml"))]
    seeds.append(voc_xml(VocImage("syn00000_z2")).encode())
    ds = tmp_path / "voc"
    shutil.copytree(synth_dirs["pano"] / "Images", ds / "Images")
    shutil.copytree(synth_dirs["pano"] / "ImageSets", ds / "ImageSets")
    (ds / "Annotations").mkdir()
    fuzz = Fuzz("voc-xml", tmp_path)
    target = ds / "Annotations" / "syn00000_z2.xml"
    for i in range(N):
        target.write_bytes(mutate(fuzz.rng.choice(seeds), fuzz.rng))
        fuzz.check(i, lambda: read_pasadena(ds))
    fuzz.done()


def test_fuzz_coco_json(synth_dirs, tmp_path) -> None:
    seeds = [json.loads((synth_dirs["dash"] / "annotations" / "instances.json").read_text()),
             coco_doc(2, 128, 72)]
    ds = tmp_path / "coco"
    shutil.copytree(synth_dirs["dash"] / "images", ds / "images")
    (ds / "annotations").mkdir()
    target = ds / "annotations" / "instances.json"
    fuzz = Fuzz("coco-json", tmp_path)
    for i in range(N):
        seed = fuzz.rng.choice(seeds)
        if fuzz.rng.random() < 0.6:
            text = mutate_json(seed, fuzz.rng).encode()
        else:
            text = mutate(json.dumps(seed).encode(), fuzz.rng)
        target.write_bytes(text)
        fuzz.check(i, lambda: read_coco(ds))
    fuzz.done()


def _png_seeds(jpegs: list[Path]) -> list[bytes]:
    """PNGs carrying the EXIF and XMP of real photos (eXIf and iTXt chunks)."""
    seeds = []
    for path in jpegs:
        with Image.open(path) as im:
            exif, xmp = im.info.get("exif"), im.info.get("xmp")
        if not exif and not xmp:
            continue
        info = PngImagePlugin.PngInfo()
        if xmp:
            info.add_itxt("XML:com.adobe.xmp", xmp.decode("utf-8", "replace")
                          if isinstance(xmp, bytes) else xmp)
        buffer = io.BytesIO()
        Image.new("RGB", (32, 16)).save(buffer, "PNG", pnginfo=info, exif=exif or b"")
        seeds.append(buffer.getvalue())
    return seeds


@pytest.mark.parametrize("kind", ["jpeg", "png"])
def test_fuzz_exif_xmp(kind, realdata, tmp_path) -> None:
    jpegs = [p for p in _real_files(".jpg", ".jpeg") if p.stat().st_size < 8 * 2**20]
    if kind == "jpeg":
        seeds = [_header(p.read_bytes()) for p in jpegs]
        seeds += [p.read_bytes() for p in _real_files(".png")][:2]
    else:
        seeds = _png_seeds(jpegs) + [p.read_bytes() for p in _real_files(".png")]
    assert seeds
    fuzz = Fuzz(f"exif-xmp-{kind}", tmp_path)
    folder = tmp_path / "photos"
    folder.mkdir()
    suffix = ".jpg" if kind == "jpeg" else ".png"
    for i in range(N):
        seed = fuzz.rng.choice(seeds)
        path = folder / f"m{i:04d}{suffix}"
        path.write_bytes(mutate(seed, fuzz.rng, region=min(len(seed), 70_000)))
        fuzz.check(i, lambda p=path: read_image_pose_notes(p))
        fuzz.check(i, lambda p=path: read_image_metadata(p))
    fuzz.check(N, lambda: read_folder(folder))  # the folder reader over all of them at once
    fuzz.done()


def test_fuzz_scene_pickles(tmp_path) -> None:
    scenes = [["p0", "p1", "p2", "p3"], ("p4_z2", "p5"), ["p6"]]
    objects = [scenes, {"train": scenes, "val": [["p7", "p8"]]}, [tuple(s) for s in scenes]]
    seeds = [pickle.dumps(o, protocol=p) for o in objects for p in range(6)]
    fuzz = Fuzz("scene-pickle", tmp_path)
    target = tmp_path / "scenes.pkl"
    for i in range(N):
        target.write_bytes(mutate(fuzz.rng.choice(seeds), fuzz.rng))
        fuzz.check(i, lambda: read_scene_pickle(target))
    fuzz.done()


def _csv_seeds(*names: str) -> list[bytes]:
    found = []
    for name in names:
        path = REALDATA / name
        if path.is_file():
            found.append(b"\n".join(path.read_bytes().splitlines()[:60]) + b"\n")
    return found


def test_fuzz_bearings_and_points_csv(tmp_path) -> None:
    seeds = _csv_seeds("streetview_objectmapping/Sample dataset/Traffic lights 50/"
                       "detection_input.csv")
    points = _csv_seeds("streetview_objectmapping/Sample dataset/Traffic lights 50/"
                        "ground_truth.csv", "streetview_objectmapping/DublinTL/DublinTL_2015.csv")
    seeds.append(b"lat,lon,bearing,depth,camera\n34.1,-118.1,90,5,a\n34.1,-118.1,180,,a\n")
    points.append(b"lat,lon,difficult\n34.1,-118.1,0\n34.2,-118.2,true\n")
    fuzz = Fuzz("bearings-csv", tmp_path)
    target = tmp_path / "b.csv"
    for i in range(N):
        target.write_bytes(mutate(fuzz.rng.choice(seeds), fuzz.rng))
        fuzz.check(i, lambda: read_bearings_csv(target))
        target.write_bytes(mutate(fuzz.rng.choice(points), fuzz.rng))
        fuzz.check(i, lambda: read_points_csv(target))
    fuzz.done()


def test_fuzz_poses_csv(tmp_path) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["image", "lat", "lon", "heading", "camera", "hfov_deg", "height_m", "split"])
    for k in range(6):
        writer.writerow([f"sub/img{k}.jpg", 34.1 + k * 1e-4, -118.1, 90 + k, "pinhole", 65, 2.5,
                         "train"])
    seeds = [buffer.getvalue().encode(), *_csv_seeds("opensfm_berlin/tracks_example.csv")]
    fuzz = Fuzz("poses-csv", tmp_path)
    folder = tmp_path / "photos"
    (folder / "sub").mkdir(parents=True)
    Image.new("RGB", (32, 16)).save(folder / "sub" / "img0.jpg")
    target = folder / "poses.csv"
    for i in range(N):
        target.write_bytes(mutate(fuzz.rng.choice(seeds), fuzz.rng))
        fuzz.check(i, lambda: read_sidecar(target))
        if i % 10 == 0:
            fuzz.check(i, lambda: read_folder(folder))
    fuzz.done()
