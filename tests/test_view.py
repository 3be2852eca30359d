"""geograph view: the HTML page of a map, checked as a file and in headless Chromium."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from geograph_cli.errors import UsageError
from geograph_cli.export import cameras_layer, detections_layer, objects_layer, rays_layer
from geograph_cli.export.html import CAMERA_HEX, RAY_HEX, SCORE_HEX, check_tiles
from geograph_cli.export.vector import write_layers
from geograph_cli.viewing.page import ViewOptions, crop_thumbnail, view_map

LAT = 34.1500 + np.array([0.0, 0.0002, 0.0004])
LON = -118.1400 + np.array([0.0, 0.0001, 0.0002])
CAM_LAT = LAT - 0.0001
SCORES = [0.95, 0.5, 0.1]  # one per colour bin at the ends and the middle


def write_photo(path: Path) -> Path:
    """A 200x100 photo: a green square (the object) on grey."""
    image = np.full((100, 200, 3), 128, dtype=np.uint8)
    image[30:70, 80:120] = (40, 200, 40)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image)
    return path


def write_map(folder: Path, photo: Path | None, name: str = "m.gpkg",
              classes: tuple[str, ...] = ("tree", "tree", "sign")) -> Path:
    """A map of 3 objects seen by 3 cameras, like geograph map writes it."""
    photo_path = str(photo) if photo is not None else str(folder / "gone.jpg")
    n = len(LAT)
    layers = {
        "objects": objects_layer(LAT, LON, SCORES, [2, 2, 1], [0.5, 1.0, np.nan],
                                 list(classes)),
        "detections": detections_layer(["a"] * n, [[80, 30, 120, 70]] * n, [0.9, 0.8, 0.7],
                                       [0, 1, 2], LAT, LON, list(classes),
                                       {"image_path": np.array([photo_path] * n,
                                                               dtype=object)}),
        "cameras": cameras_layer(CAM_LAT, LON, [0.0, 90.0, 180.0], ["a", "b", "c"]),
        "rays": rays_layer(CAM_LAT, LON, LAT, LON, [0, 1, 2],
                           {"image": np.array(["a", "b", "c"], dtype=object)}),
    }
    path = folder / name
    write_layers(path, layers, all_layers=True)
    return path


def test_page_embeds_leaflet_and_the_data_and_loads_nothing(tmp_path: Path) -> None:
    photo = write_photo(tmp_path / "photos" / "a.jpg")
    result = view_map(write_map(tmp_path, photo), tmp_path / "m.html")
    assert (result.objects, result.cameras, result.rays, result.thumbnails) == (3, 3, 3, 3)
    html = (tmp_path / "m.html").read_text()
    assert "Leaflet 1.9" in html  # the library itself, not a link to it
    # Nothing is fetched: no element or stylesheet loads a remote or local file (the
    # only links are the credits' <a href>, followed on a click alone).
    assert not re.search(r"""src\s*=\s*["']?(https?:|//|file:)""", html)
    assert not re.search(r"<link\b", html)
    assert not re.search(r"url\(\s*['\"]?(https?:|//)", html)
    assert "Content-Security-Policy" in html and "default-src 'none'" in html
    assert len(re.findall(r'"jpeg":"[A-Za-z0-9+/=]+"', html)) == 3
    assert not list(tmp_path.glob(".*tmp"))


def test_text_from_the_map_cannot_break_out_of_the_script(tmp_path: Path) -> None:
    bad = "</script><script>alert(1)</script>"
    path = write_map(tmp_path, None, classes=(bad, "tree", "tree"))
    view_map(path, tmp_path / "m.html", ViewOptions(thumbnails=0))
    html = (tmp_path / "m.html").read_text()
    assert bad not in html and "alert(1)" in html  # there, but escaped (\u003c/script...)


def test_thumbnail_crop_is_the_padded_box(tmp_path: Path) -> None:
    import base64

    rgb = cv2.cvtColor(cv2.imread(str(write_photo(tmp_path / "p.jpg"))), cv2.COLOR_BGR2RGB)
    text, width = crop_thumbnail(rgb, np.array([80, 30, 120, 70]), 48)
    thumb = cv2.imdecode(np.frombuffer(base64.b64decode(text), np.uint8), cv2.IMREAD_COLOR)
    assert thumb.shape[:2] == (48, width) and abs(width - 48) <= 1  # square box, square crop
    centre = thumb[24, 24]
    assert centre[1] > 150 and centre[0] < 100  # the green object in the middle (BGR)
    assert abs(int(thumb[1, 1, 1]) - 128) < 30  # grey padding at the corner


def test_missing_photos_are_counted_not_fatal(tmp_path: Path) -> None:
    messages: list[str] = []
    result = view_map(write_map(tmp_path, None), tmp_path / "m.html", issue=messages.append)
    assert result.objects == 3 and result.thumbnails == 0
    assert len(result.missing) == 1 and "gone.jpg: not found" in messages[0]
    # --images finds them by file name in another folder.
    write_photo(tmp_path / "moved" / "gone.jpg")
    again = view_map(tmp_path / "m.gpkg", tmp_path / "n.html",
                     ViewOptions(images=tmp_path / "moved"))
    assert again.thumbnails == 3 and not again.missing


def test_single_layer_maps_read_their_sibling_layers(tmp_path: Path) -> None:
    path = write_map(tmp_path, write_photo(tmp_path / "a.jpg"), name="m.geojson")
    assert sorted(p.name for p in tmp_path.glob("m.*.geojson")) == [
        "m.cameras.geojson", "m.detections.geojson", "m.objects.geojson", "m.rays.geojson"]
    result = view_map(tmp_path / "m.objects.geojson", tmp_path / "m.html")
    assert (result.objects, result.cameras, result.rays, result.thumbnails) == (3, 3, 3, 3)
    assert path.suffix == ".geojson"


def test_tiles_must_be_a_url_template() -> None:
    assert check_tiles(None) is None
    assert check_tiles("https://tile.openstreetmap.org/{z}/{x}/{y}.png")
    with pytest.raises(UsageError, match="http"):
        check_tiles("tiles/{z}/{x}/{y}.png")
    with pytest.raises(UsageError, match=r"lacks \{y\}"):
        check_tiles("https://example.org/{z}/{x}.png")


def test_view_cli_writes_the_page_and_refuses_bad_input(cli, tmp_path: Path) -> None:
    path = write_map(tmp_path, write_photo(tmp_path / "a.jpg"))
    res = cli("view", path)
    assert res.code == 0, res.stderr
    assert (tmp_path / "m.html").is_file() and "3 objects" in res.stderr
    res = cli("view", path)
    assert res.code == 2 and "--overwrite" in res.stderr
    for args, message in (([path, "-o", tmp_path / "x.png"], ".html"),
                          ([tmp_path / "none.gpkg"], "does not exist"),
                          ([path, "-o", tmp_path / "y.html", "--thumbnails", "-1"],
                           "--thumbnails"),
                          ([path, "-o", tmp_path / "y.html", "--tiles", "ftp://x/{z}/{x}/{y}"],
                           "--tiles")):
        res = cli("view", *args)
        assert res.code == 2 and message in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
    (tmp_path / "notamap.gpkg").write_text("not a geopackage")
    res = cli("view", tmp_path / "notamap.gpkg", "-o", tmp_path / "z.html")
    assert res.code == 1 and "notamap.gpkg" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "z.html").exists()


# --- in a browser -----------------------------------------------------------------------

def chromium() -> str | None:
    """The Chromium (or Chrome) executable, if one is installed."""
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


def run_chromium(profile: Path, url: str, *args: str) -> subprocess.CompletedProcess:
    """Headless Chromium on a fresh profile with every background fetch off."""
    exe = chromium()
    assert exe is not None
    command = [exe, "--headless", "--no-sandbox", "--disable-gpu",
               "--disable-background-networking", "--disable-component-update",
               "--disable-sync", "--no-first-run", "--disable-default-apps",
               "--disable-extensions", f"--user-data-dir={profile}", "--window-size=900,700",
               "--hide-scrollbars", "--virtual-time-budget=5000", *args, url]
    env = {**os.environ, "HOME": str(profile)}
    return subprocess.run(command, capture_output=True, text=True, timeout=90, env=env,
                          check=False)


def _hex(colour: str) -> np.ndarray:
    return np.array([int(colour[i:i + 2], 16) for i in (5, 3, 1)])  # as BGR


def _pixels(image: np.ndarray, colour: str, tol: int = 6) -> int:
    return int(np.all(np.abs(image.astype(int) - _hex(colour)) <= tol, axis=2).sum())


def _largest_blob(image: np.ndarray, colour: str, tol: int = 6) -> int:
    mask = np.all(np.abs(image.astype(int) - _hex(colour)) <= tol, axis=2).astype(np.uint8)
    count, _, stats, _ = cv2.connectedComponentsWithStats(mask)
    return int(stats[1:, cv2.CC_STAT_AREA].max()) if count > 1 else 0


@pytest.mark.skipif(chromium() is None,
                    reason="Chromium not found (Debian: apt-get install chromium)")
def test_page_renders_markers_without_errors_in_headless_chromium(tmp_path: Path) -> None:
    path = write_map(tmp_path, write_photo(tmp_path / "a.jpg"))
    page = tmp_path / "m.html"
    view_map(path, page)
    url = page.resolve().as_uri()
    dom = run_chromium(tmp_path / "profile1", url, "--dump-dom", "--enable-logging=stderr",
                       "--v=0")
    assert dom.returncode == 0, dom.stderr[-2000:]
    # Chromium logs every console message (errors, failed loads, warnings) as CONSOLE.
    console = [line for line in dom.stderr.splitlines() if ":CONSOLE" in line]
    assert console == [], console
    body = re.search(r"</head>\s*<body[^>]*>", dom.stdout).group(0)
    # The page's own report: the data went onto the map; no script error, no blocked load.
    assert 'data-gg-ready="3 objects, 3 cameras"' in body, body
    assert "data-gg-errors" not in body, body
    assert len(re.findall(r'<path[^>]*class="[^"]*gg-object', dom.stdout)) == 3
    assert len(re.findall(r'<path[^>]*class="[^"]*gg-camera', dom.stdout)) == 3
    assert not re.search(r'<path[^>]*class="[^"]*gg-ray', dom.stdout)  # on a click only

    # Opened on object 0: its popup with the crop and its ray are drawn.
    opened = run_chromium(tmp_path / "profile2", url + "#object=0", "--dump-dom",
                          "--enable-logging=stderr", "--v=0")
    assert [line for line in opened.stderr.splitlines() if ":CONSOLE" in line] == []
    assert len(re.findall(r'<path[^>]*class="[^"]*gg-ray', opened.stdout)) == 1
    assert 'class="gg-thumb"' in opened.stdout
    assert "data-gg-errors" not in re.search(r"</head>\s*<body[^>]*>", opened.stdout).group(0)

    shot = tmp_path / "shot.png"
    res = run_chromium(tmp_path / "profile3", url, f"--screenshot={shot}")
    assert res.returncode == 0 and shot.is_file(), res.stderr[-2000:]
    image = cv2.imread(str(shot))
    assert image.shape[:2] == (700, 900)
    # Each object's circle (radius 8 px) is on screen in its score's colour: a blob of at
    # least 120 px (the legend's keys are 11 px wide, about 70 px); cameras in theirs.
    for colour in (SCORE_HEX[4], SCORE_HEX[2], SCORE_HEX[0]):
        assert _largest_blob(image, colour) >= 120, colour
    assert _pixels(image, CAMERA_HEX) >= 3 * 20
    assert _pixels(image, RAY_HEX, tol=12) == 0
    res = run_chromium(tmp_path / "profile4", url + "#object=0", f"--screenshot={shot}")
    assert _pixels(cv2.imread(str(shot)), RAY_HEX, tol=12) > 20  # the opened object's ray


def test_tiles_are_the_only_thing_the_page_may_load(tmp_path: Path) -> None:
    path = write_map(tmp_path, None)
    view_map(path, tmp_path / "m.html",
             ViewOptions(tiles="https://{s}.tile.example.org/{z}/{x}/{y}.png",
                         attribution="© Example", thumbnails=0))
    html = (tmp_path / "m.html").read_text()
    policy = re.search(r'Content-Security-Policy" content="([^"]+)"', html).group(1)
    assert "img-src data: https://*.tile.example.org" in policy
    assert "https://{s}.tile.example.org/{z}/{x}/{y}.png" in html and " Example" in html


@pytest.mark.skipif(chromium() is None,
                    reason="Chromium not found (Debian: apt-get install chromium)")
def test_the_browser_check_sees_errors_and_outside_loads(tmp_path: Path) -> None:
    # The same page with a script error and an image from the network: both are caught.
    # The page runs only scripts its policy names by hash, so the broken one's is added.
    import base64
    import hashlib

    view_map(write_map(tmp_path, None), tmp_path / "m.html", ViewOptions(thumbnails=0))
    html = (tmp_path / "m.html").read_text()
    code = "notDefined();"
    digest = base64.b64encode(hashlib.sha256(code.encode()).digest()).decode()
    broken = html.replace("</body>", '<img src="https://example.org/x.png">'
                          f"<script>{code}</script></body>", 1)
    (tmp_path / "broken.html").write_text(broken)
    (tmp_path / "allowed.html").write_text(
        broken.replace("script-src ", f"script-src 'sha256-{digest}' ", 1))
    dom = run_chromium(tmp_path / "profile", (tmp_path / "allowed.html").resolve().as_uri(),
                       "--dump-dom", "--enable-logging=stderr", "--v=0")
    body = re.search(r"</head>\s*<body[^>]*>", dom.stdout).group(0)
    assert "notDefined" in body and "blocked: https://example.org" in body, body
    assert any(":CONSOLE" in line for line in dom.stderr.splitlines())
    # Without its hash the added script does not run at all: blocked, and reported so.
    dom = run_chromium(tmp_path / "profile2", (tmp_path / "broken.html").resolve().as_uri(),
                       "--dump-dom")
    body = re.search(r"</head>\s*<body[^>]*>", dom.stdout).group(0)
    assert "notDefined" not in body and "blocked: inline (script-src" in body, body
