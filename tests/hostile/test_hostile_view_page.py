"""The page geograph view writes treats every string from the map and the command line as
text: --tiles must be a plain URL template, the attribution is escaped, the policy runs
only the page's own scripts (by hash), and in headless Chromium a page built from markup
payloads (in photo, image, class, attribute and file names, provenance, attribution)
never runs one, with every tooltip and popup opened.
"""

from __future__ import annotations

import base64
import hashlib
import re

import pandas as pd
import pyogrio
import pytest
from hostile_fixtures import assert_one_line
from test_hostile_view_values import base_layers, write_gpkg, write_photo
from test_view import chromium, run_chromium

from geograph_cli.export.html import PageData, check_tiles, map_page_html
from geograph_cli.viewing.page import ViewOptions, view_map

TITLE = "GeoGraph map"


def payload(tag: str) -> str:
    """Markup that would set document.title to tag if it ever ran."""
    return f"<img src=x onerror=document.title='{tag}'>"


@pytest.mark.parametrize("tiles", [
    "https://a.example\"><img src=x onerror=document.title='T'><x a=\"/{z}/{x}/{y}.png",
    "https://tile.example.org/{z}/{x}/{y}.png\"><script>alert(1)</script>",
    "https://tile.example.org/{z}/{x}/{y}.png'",
    "https://tile.example.org/{z}/{x}/{y} .png",
    "https://tile.example.org/{z}/{x}/{y}.png\n",
    "https://tile.example.org/{z}/<b>/{x}/{y}.png",
    "https://tile.example.org;script-src */{z}/{x}/{y}.png",
    "https://tile.example.org 'unsafe-inline'/{z}/{x}/{y}.png",
    "https://user:pw@tile.example.org/{z}/{x}/{y}.png",
    "https://{{ 7*7 }}.example.org/{z}/{x}/{y}.png",
    "https://tile.example.org/{z}/{x}/{y}.png?k={{ cycler }}",
    "https://tile.example.org/{z}/{x}/{y}.png#frag",
    "https://tile.example.org/{z}/{x}/{y}\\.png",
    "https://tile.example.org/{z}/{x}/{foo}/{y}.png",
    "javascript:alert(1)//{z}/{x}/{y}",
    "data:text/html,{z}{x}{y}",
    "//tile.example.org/{z}/{x}/{y}.png",
    "https://tile.example.org/{z}/{x}.png",
    "https://tile.exämple.org/{z}/{x}/{y}.png",
])
def test_tiles_that_are_not_a_plain_url_template_are_refused(tiles, cli, tmp_path) -> None:
    path = write_gpkg(tmp_path / "m.gpkg", base_layers(write_photo(tmp_path / "a.jpg")))
    res = cli("view", path, "--tiles", tiles)
    assert res.code == 2, res.stderr
    assert_one_line(res.stderr, "--tiles")
    assert not (tmp_path / "m.html").exists()


@pytest.mark.parametrize("tiles, source", [
    ("https://tile.openstreetmap.org/{z}/{x}/{y}.png", "https://tile.openstreetmap.org"),
    ("https://{s}.tile.example.org/{z}/{x}/{y}.png", "https://*.tile.example.org"),
    ("https://maps{s}.example.at/basemap/{z}/{-y}/{x}.jpeg", "https://*.example.at"),
    ("http://localhost:8080/tiles/{z}/{x}/{y}{r}.png?key=a-b_c~1&style=x,y",
     "http://localhost:8080"),
])
def test_plain_url_templates_are_accepted_and_only_their_host_may_load(tiles, source):
    assert check_tiles(tiles) == tiles
    html = map_page_html(PageData(TITLE, [], []), tiles, "© Example")
    policy = re.search(r'Content-Security-Policy" content="([^"]+)"', html).group(1)
    assert f"img-src data: {source};" in policy


def _policy(html: str) -> dict[str, list[str]]:
    text = re.search(r'<meta http-equiv="Content-Security-Policy" content="([^"]+)">',
                     html).group(1)
    return {part.split()[0]: part.split()[1:] for part in text.split(";") if part.strip()}


def test_the_page_runs_only_its_own_scripts_and_no_inline_handlers(tmp_path) -> None:
    layers = base_layers(write_photo(tmp_path / "a.jpg"))
    layers["objects"]["class"] = [payload("C"), "tree", "tree"]
    view_map(write_gpkg(tmp_path / "m.gpkg", layers), tmp_path / "m.html",
             ViewOptions(tiles="https://tile.example.org/{z}/{x}/{y}.png",
                         attribution=payload("A")))
    html = (tmp_path / "m.html").read_text()
    policy = _policy(html)
    assert policy["default-src"] == ["'none'"] and policy["base-uri"] == ["'none'"]
    for directive in ("script-src", "style-src"):
        assert "'unsafe-inline'" not in policy[directive]
        assert policy[directive] and all(s.startswith("'sha256-") for s in policy[directive])
    blocks = re.findall(r"<script([^>]*)>(.*?)</script>", html, re.DOTALL)
    run = [body for attrs, body in blocks if 'type="application/json"' not in attrs]
    assert len(run) >= 3 and not any("src" in attrs for attrs, _ in blocks)
    digests = {"'sha256-" + base64.b64encode(hashlib.sha256(body.encode()).digest()).decode()
               + "'" for body in run}
    assert digests == set(policy["script-src"])
    # No event handler attribute anywhere in the markup (the script builds every node).
    markup = re.sub(r"<(script|style)\b[^>]*>.*?</\1>", "", html, flags=re.DOTALL)
    assert not re.search(r"<[^>]*\son[a-z]+\s*=", markup, re.IGNORECASE)
    # The data block holds the payload escaped; the credit line is HTML-escaped text (in a
    # JavaScript string, where folium writes '&' as \u0026).
    assert payload("C") not in html and payload("A") not in html
    assert "\\u0026lt;img src=x onerror=document.title=\\u0026#x27;A" in html


def test_a_map_file_name_with_markup_is_an_escaped_title(tmp_path) -> None:
    name = "<svg onload=document.title='N'>.gpkg"
    path = write_gpkg(tmp_path / name, base_layers(write_photo(tmp_path / "a.jpg")))
    view_map(path, tmp_path / "m.html", ViewOptions(thumbnails=0))
    html = (tmp_path / "m.html").read_text()
    assert "<title>GeoGraph map &lt;svg onload=document.title=&#x27;N&#x27;&gt;.gpkg</title>" \
        in html
    assert "<svg onload" not in html


# Opens every tooltip and popup of the page's map (a headless browser cannot hover), then
# marks <body> with how many it opened.
HARNESS = """
(function () {
  function openAll() {
    var layers = [];
    Object.keys(window).forEach(function (k) {
      if (/^map_/.test(k) && window[k] instanceof L.Map) {
        window[k].eachLayer(function (l) { layers.push(l); });
      }
    });
    var opened = 0;
    layers.forEach(function (l) {
      if (l.getPopup && l.getPopup()) { l.getPopup().options.autoClose = false; }
    });
    layers.forEach(function (l) {
      if (l.getTooltip && l.getTooltip()) { l.openTooltip(); opened++; }
      if (l.getPopup && l.getPopup()) { l.openPopup(); opened++; }
    });
    document.body.setAttribute("data-harness-opened", String(opened));
  }
  window.addEventListener("load", function () { setTimeout(openAll, 50); });
})();
"""


def _with_harness(html: str, keep_policy: bool) -> str:
    """The page with HARNESS appended: allowed by its hash where the policy is kept, or
    with the policy removed, so the page's own text handling is all that stands."""
    if keep_policy:
        digest = base64.b64encode(hashlib.sha256(HARNESS.encode()).digest()).decode()
        html = html.replace("script-src ", f"script-src 'sha256-{digest}' ", 1)
    else:
        html = re.sub(r'<meta http-equiv="Content-Security-Policy"[^>]*>', "", html, count=1)
    return html.replace("</body>", f"<script>{HARNESS}</script></body>", 1)


@pytest.mark.skipif(chromium() is None,
                    reason="Chromium not found (Debian: apt-get install chromium)")
def test_markup_in_map_strings_never_runs_in_headless_chromium(tmp_path) -> None:
    photo = write_photo(tmp_path / f"{payload('PHOTO')}.jpg")
    layers = base_layers(photo)
    layers["objects"]["class"] = [payload("CLASS"), "</script><script>document.title="
                                  "'BREAK'</script>", "{{ 7*7 }}"]
    layers["objects"][payload("COLUMN")] = [payload("VALUE"), "x", "y"]
    layers["detections"]["image"] = [payload("IMAGE")] * 3
    layers["cameras"]["image"] = [payload("CAMERA"), "<svg onload=document.title='SVG'>",
                                  "b"]
    path = write_gpkg(tmp_path / "m.gpkg", layers)
    meta = pd.DataFrame({"key": ["created_by", "model"],
                         "value": [payload("META"), f"/models/{payload('MODEL')}"]})
    pyogrio.write_dataframe(meta, path, layer="meta", driver="GPKG")
    page = tmp_path / "m.html"
    result = view_map(path, page, ViewOptions(tiles="http://127.0.0.1:9/{z}/{x}/{y}.png",
                                              attribution=payload("ATTRIBUTION")))
    assert (result.objects, result.cameras, result.thumbnails) == (3, 3, 3)
    html = page.read_text()
    for keep_policy in (True, False):
        copy = tmp_path / f"harness{int(keep_policy)}.html"
        copy.write_text(_with_harness(html, keep_policy))
        dom = run_chromium(tmp_path / f"profile{int(keep_policy)}", copy.resolve().as_uri(),
                           "--dump-dom").stdout
        body = re.search(r"</head>\s*<body[^>]*>", dom).group(0)
        assert 'data-harness-opened="6"' in body and "data-gg-ready" in body, body
        assert "blocked: inline" not in body, body  # the page's own scripts and styles run
        assert re.search(r"<title>(.*?)</title>", dom).group(1) == "GeoGraph map m.gpkg"
        # Every string is there, as text: tooltips, popups, legend and credit line.
        for tag in ("CAMERA", "CLASS", "COLUMN", "VALUE", "META", "ATTRIBUTION"):
            assert f"&lt;img src=x onerror=document.title='{tag}'&gt;" in dom, tag
        assert "MODEL" in dom and "{{ 7*7 }}" in dom and "&lt;svg onload" in dom
        assert 'title="&lt;img src=x onerror' in dom or "title=\"<img src=x" in dom
        assert '<img src="x"' not in dom and '<svg onload="' not in dom
