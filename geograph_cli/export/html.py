"""One self-contained HTML page of a map: Leaflet embedded, no server, no internet.

The page is built with ``folium-offline`` (folium with Leaflet's JS and CSS written into
the page instead of linked from a CDN) and one script of ours that draws the map's data,
embedded as JSON: objects as circles coloured by score (the QGIS style's bins, red low,
green high), cameras as small blue dots, and on a click on an object its popup
(attributes and the image crops of its detections, embedded as base64 JPEG) and its rays
(camera -> object lines). Basemap tiles are optional (a URL template such as
``https://tile.openstreetmap.org/{z}/{x}/{y}.png``); without them the page loads nothing
at all from anywhere, and a Content-Security-Policy in the page holds it to that.

Every string from the map reaches the page as text: the data sits in a JSON block that
is never run, our script builds popups and tooltips as DOM nodes (textContent, no HTML
strings), the basemap's credit line is escaped, and the Content-Security-Policy allows
only the page's own scripts by their SHA-256 hashes (no 'unsafe-inline', no inline event
handlers), so markup smuggled in through a file name or class name could not run.

``PAGE.html#object=ID`` opens with that object's popup and rays. The page reports its
own state in ``<body>``'s attributes for tests and scripts:
``data-gg-ready`` (the numbers drawn) once the data is on the map, ``data-gg-errors``
with any script error or blocked load.
"""

from __future__ import annotations

import base64
import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from geograph_cli.errors import RunError, UsageError
from geograph_cli.files import write_bytes_atomically

# Score bins and colours: the same as the QGIS style (export.qgis).
SCORE_EDGES = (0.2, 0.4, 0.6, 0.8)
SCORE_HEX = ("#d7191c", "#fdae61", "#ffffbf", "#a6d96a", "#1a9641")
CAMERA_HEX = "#2c7bb6"
RAY_HEX = "#7b3294"


@dataclass
class PageData:
    """What the page shows. objects: dicts with id, class, score, lat, lon, rays
    ([[cam_lat, cam_lon], ...]), thumbs ({image, jpeg (base64), width, height}) and
    attributes (a dict shown in the popup);
    cameras: dicts with image, lat, lon, heading; meta: the map's provenance rows."""

    title: str
    objects: list[dict[str, Any]]
    cameras: list[dict[str, Any]]
    meta: dict[str, str] = field(default_factory=dict)


# A tile host: DNS labels (ASCII; punycode for others), the first of them may hold {s}
# (Leaflet's subdomains), an optional port. It goes into the page's CSP as it stands, so
# anything else (quotes, spaces, ';', userinfo) is refused rather than quoted.
_LABEL = r"[A-Za-z0-9](?:[A-Za-z0-9-]*[A-Za-z0-9])?"
_TILE_HOST = re.compile(rf"(?:[A-Za-z0-9-]*\{{s\}}[A-Za-z0-9-]*\.)?{_LABEL}(?:\.{_LABEL})*"
                        r"(?::[0-9]{1,5})?")
_TILE_URL = re.compile(r"(https?)://([^/?#]*)(/.*)", re.DOTALL)
# Path and query: URL characters only, never quotes, angle brackets, backslashes or spaces.
_TILE_PATH_CHARS = re.compile(r"[A-Za-z0-9._~%!$&()*+,;=:@/?-]*")
# Leaflet's own placeholders ({-y}: TMS rows); any other {name} would stop its tile layer.
_TILE_FIELDS = ("{s}", "{z}", "{x}", "{y}", "{-y}", "{r}")


def check_tiles(url: str | None) -> str | None:
    """A basemap URL template: http(s)://HOST/PATH with {z}, {x} and {y} (or {-y}), Leaflet's
    placeholders only, and URL characters only; UsageError naming --tiles if not."""
    if url is None:
        return None
    shown = url if len(url) <= 120 else url[:117] + "..."
    found = _TILE_URL.fullmatch(url)
    if found is None:
        raise UsageError(f"--tiles {shown!r}: give an http(s) URL template such as "
                         "https://tile.openstreetmap.org/{z}/{x}/{y}.png")
    _, host, rest = found.groups()
    if not _TILE_HOST.fullmatch(host):
        raise UsageError(f"--tiles {shown!r}: the host {host!r} is not a plain host name "
                         "(letters, digits, '-' and '.', {s} in its first label, a :port)")
    fields = re.findall(r"\{[^{}]*\}", rest)
    unknown = sorted({f for f in fields if f not in _TILE_FIELDS or f == "{s}"})
    if unknown:
        raise UsageError(f"--tiles {shown!r}: unknown placeholder(s) {', '.join(unknown)} "
                         "(Leaflet fills {z}, {x}, {y}, {-y}, {r}, and {s} in the host)")
    bare = re.sub(r"\{[^{}]*\}", "", rest)
    if not _TILE_PATH_CHARS.fullmatch(bare):
        bad = sorted({c for c in bare if not _TILE_PATH_CHARS.fullmatch(c)})
        raise UsageError(f"--tiles {shown!r}: characters not allowed in a URL template: "
                         f"{' '.join(repr(c) for c in bad)}")
    missing = [k for k in ("{z}", "{x}") if k not in fields]
    if "{y}" not in fields and "{-y}" not in fields:
        missing.append("{y}")
    if missing:
        raise UsageError(f"--tiles {shown!r}: the template lacks {', '.join(missing)}")
    return url


def _script_json(value: Any) -> str:
    """JSON safe inside a <script> element (no '</script>', no HTML specials)."""
    text = json.dumps(value, allow_nan=False, separators=(",", ":"))
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _bounds(data: PageData) -> list[list[float]]:
    lats = [o["lat"] for o in data.objects] + [c["lat"] for c in data.cameras]
    lons = [o["lon"] for o in data.objects] + [c["lon"] for c in data.cameras]
    if not lats:
        return [[-1.0, -1.0], [1.0, 1.0]]
    pad = 1e-4  # about 10 m, so a map of one point still has a view
    return [[min(lats) - pad, min(lons) - pad], [max(lats) + pad, max(lons) + pad]]


_GUARD = """<script>
(function () {
  // Record script errors and blocked loads on <body> (read by tests and scripts).
  function note(text) {
    var body = document.body;
    if (!body) { document.addEventListener("DOMContentLoaded", function () { note(text); });
                 return; }
    var before = body.getAttribute("data-gg-errors");
    body.setAttribute("data-gg-errors", (before ? before + " | " : "") + text);
  }
  window.addEventListener("error", function (e) { note("error: " + (e.message || e.type)); },
                          true);
  var consoleError = console.error;
  console.error = function () {
    note("console: " + Array.prototype.join.call(arguments, " "));
    return consoleError.apply(console, arguments);
  };
  document.addEventListener("securitypolicyviolation", function (e) {
    note("blocked: " + e.blockedURI + " (" + e.violatedDirective + ")"); });
})();
</script>"""

_CSS = """<style>
.gg-legend { background: rgba(255,255,255,0.92); padding: 6px 9px; border-radius: 4px;
  font: 12px/1.35 sans-serif; box-shadow: 0 0 4px rgba(0,0,0,0.3); max-width: 320px; }
.gg-legend i { display: inline-block; width: 11px; height: 11px; margin-right: 5px;
  border: 1px solid #333; border-radius: 6px; vertical-align: -1px; }
.gg-popup table { border-collapse: collapse; font: 12px sans-serif; }
.gg-popup td { padding: 1px 6px 1px 0; }
.gg-thumbs { white-space: nowrap; }
.gg-popup img { margin: 3px 3px 0 0; border: 1px solid #999; }
</style>"""

_SCRIPT = """
(function () {
  var map = %(map)s;
  // The data is a JSON block of the page, parsed, never run.
  var data = JSON.parse(document.getElementById("gg-data").textContent);
  var edges = %(edges)s, colours = %(colours)s;
  function colour(score) {
    for (var i = 0; i < edges.length; i++) { if (score < edges[i]) { return colours[i]; } }
    return colours[colours.length - 1];
  }
  function el(tag, text, cls) {
    var e = document.createElement(tag);
    if (text !== undefined && text !== null) { e.textContent = String(text); }
    if (cls) { e.className = cls; }
    return e;
  }
  function fmt(v) {
    return typeof v === "number" ? (Number.isInteger(v) ? v : v.toFixed(3)) : v;
  }
  var rays = L.layerGroup().addTo(map);
  var markers = {};
  var cameras = L.featureGroup().addTo(map);
  var objects = L.featureGroup().addTo(map);
  data.cameras.forEach(function (c) {
    L.circleMarker([c.lat, c.lon], {radius: 4, color: "#1b1b1b", weight: 1, fillOpacity: 1,
      fillColor: "%(camera)s", className: "gg-camera"})
      .bindTooltip(el("span", c.image + " (heading " +
                      (c.heading === null ? "unknown" : fmt(c.heading) + "\\u00b0") + ")"))
      .addTo(cameras);
  });
  data.objects.forEach(function (o) {
    var box = el("div", null, "gg-popup");
    box.appendChild(el("b", o["class"] + " " + o.id));
    var table = el("table");
    Object.keys(o.attributes).forEach(function (k) {
      var row = el("tr");
      row.appendChild(el("td", k)); row.appendChild(el("td", fmt(o.attributes[k])));
      table.appendChild(row);
    });
    box.appendChild(table);
    var strip = el("div", null, "gg-thumbs");
    o.thumbs.forEach(function (t) {
      var img = el("img", null, "gg-thumb"); img.src = "data:image/jpeg;base64," + t.jpeg;
      img.title = t.image; img.width = t.width; img.height = t.height;
      strip.appendChild(img);
    });
    box.appendChild(strip);
    var marker = L.circleMarker([o.lat, o.lon], {radius: 8, color: "#1b1b1b", weight: 1.5,
      fillOpacity: 1, fillColor: colour(o.score), className: "gg-object"});
    marker.bindPopup(box, {maxWidth: 640, autoPanPadding: [20, 20]});
    marker.on("click", function () {
      rays.clearLayers();
      o.rays.forEach(function (r) {
        L.polyline([r, [o.lat, o.lon]], {color: "%(ray)s", weight: 2, className: "gg-ray"})
          .addTo(rays);
      });
    });
    marker.addTo(objects);
    markers[o.id] = marker;
  });
  map.on("popupclose", function () { rays.clearLayers(); });
  L.control.layers(null, {"objects": objects, "cameras": cameras, "rays": rays},
                   {collapsed: false}).addTo(map);
  var legend = L.control({position: "bottomleft"});
  legend.onAdd = function () {
    var div = el("div", null, "gg-legend");
    div.appendChild(el("b", data.title)); div.appendChild(el("br"));
    div.appendChild(el("span", data.objects.length + " objects, " + data.cameras.length +
                        " cameras; click an object for its rays and crops"));
    div.appendChild(el("br"));
    var lower = 0;
    colours.forEach(function (c, i) {
      var upper = i < edges.length ? edges[i] : 1;
      var key = el("i"); key.style.background = c; div.appendChild(key);
      div.appendChild(el("span", "score " + lower + "\\u2013" + upper + "  "));
      lower = upper;
    });
    Object.keys(data.meta).forEach(function (k) {
      div.appendChild(el("br")); div.appendChild(el("span", k + ": " + data.meta[k]));
    });
    return div;
  };
  legend.addTo(map);
  // PAGE.html#object=ID opens that object (its popup and rays), e.g. to share a link.
  var wanted = /object=(-?\\d+)/.exec(window.location.hash);
  if (wanted && markers[wanted[1]]) {
    var chosen = markers[wanted[1]];
    chosen.fire("click"); chosen.openPopup();
  }
  document.body.setAttribute("data-gg-ready", data.objects.length + " objects, " +
                             data.cameras.length + " cameras");
})();
"""


def _sha256(text: str) -> str:
    return "'sha256-" + base64.b64encode(hashlib.sha256(text.encode("utf-8")).digest()
                                         ).decode("ascii") + "'"


_SCRIPT_BLOCK = re.compile(r"<script\b([^>]*)>(.*?)</script\s*>", re.DOTALL | re.IGNORECASE)
_STYLE_BLOCK = re.compile(r"<style\b[^>]*>(.*?)</style\s*>", re.DOTALL | re.IGNORECASE)
_DATA_TYPE = 'type="application/json"'
_CSP_MARK, _DATA_MARK = "<!--gg-csp-->", "<!--gg-data-->"


def _policy(html: str, tiles: str | None) -> str:
    """The page's Content-Security-Policy: nothing from anywhere but the page's own scripts
    and styles (by hash), data: images and the tile host's."""
    scripts, styles = [], []
    for attrs, body in _SCRIPT_BLOCK.findall(html):
        if _DATA_TYPE in attrs:
            continue  # data, never run
        if "src" in attrs.lower():
            raise RunError("the page would load a script from outside itself")
        scripts.append(_sha256(body))
    styles = [_sha256(body) for body in _STYLE_BLOCK.findall(html)]
    image_src = "data:"
    if tiles:
        parts = urlsplit(tiles)
        # A {s} subdomain: any subdomain of its parent (CSP's only wildcard is a first label).
        labels = parts.netloc.split(".")
        if "{s}" in labels[0]:
            labels[0] = "*"
        image_src += f" {parts.scheme}://{'.'.join(labels)}"
    return (f"default-src 'none'; script-src {' '.join(dict.fromkeys(scripts))}; "
            f"style-src {' '.join(dict.fromkeys(styles))}; img-src {image_src}; "
            "font-src data:; base-uri 'none'; form-action 'none'")


def map_page_html(data: PageData, tiles: str | None = None, attribution: str | None = None
                  ) -> str:
    """The page as one HTML string (see the module notes); tiles: a checked URL template,
    attribution: plain text (escaped here; Leaflet shows it as HTML)."""
    import offlinefolium as folium
    from branca.element import Element, MacroElement
    from jinja2 import Template

    tiles = check_tiles(tiles)
    fmap = folium.Map(tiles=None, control_scale=True, max_zoom=22, zoom_control=True)
    # Leaflet alone: folium also embeds jQuery, Bootstrap and Font Awesome (for its own
    # popups and icons), whose CSS asks for font files the page does not have.
    fmap.default_js = [(n, u) for n, u in fmap.default_js if n == "leaflet"]
    fmap.default_css = [(n, u) for n, u in fmap.default_css if n == "leaflet_css"]
    if tiles:
        credit = _escape(attribution if attribution else urlsplit(tiles).netloc)
        folium.TileLayer(tiles=tiles, attr=credit, max_zoom=22, max_native_zoom=19,
                         name="basemap").add_to(fmap)
    fmap.fit_bounds(_bounds(data))
    root = fmap.get_root()
    # Branca elements are Jinja templates: only constant text goes in as one; the policy
    # and the data replace these marks once the page is rendered.
    root.header.add_child(Element(_CSP_MARK), name="gg_csp", index=0)
    root.header.add_child(Element(_GUARD), name="gg_guard", index=1)
    root.header.add_child(Element(_CSS), name="gg_css")
    root.header.add_child(Element(_DATA_MARK), name="gg_data")

    script = _SCRIPT % {
        "map": "{{ this._parent.get_name() }}",
        "edges": json.dumps(list(SCORE_EDGES)), "colours": json.dumps(list(SCORE_HEX)),
        "camera": CAMERA_HEX, "ray": RAY_HEX,
    }

    class _Script(MacroElement):
        _template = Template("{% macro script(this, kwargs) %}" + script + "{% endmacro %}")

    _Script().add_to(fmap)
    html = root.render().replace("\r\n", "\n").replace("\r", "\n")
    if html.count(_CSP_MARK) != 1 or html.count(_DATA_MARK) != 1:
        raise RunError("the page template changed: its marks are missing")
    payload = _script_json({"title": data.title, "objects": data.objects,
                            "cameras": data.cameras, "meta": data.meta})
    html = html.replace(_DATA_MARK, f'<script {_DATA_TYPE} id="gg-data">{payload}</script>')
    policy = _policy(html, tiles)
    if re.search(r'["<>&\s]', policy.replace(" ", "")):
        raise RunError("the page's Content-Security-Policy would not be a plain attribute")
    html = html.replace(_CSP_MARK,
                        f'<meta http-equiv="Content-Security-Policy" content="{policy}">')
    return html.replace("<head>", f"<head>\n<title>{_escape(data.title)}</title>", 1)


def _escape(text: str) -> str:
    """Text as HTML text or a quoted attribute value."""
    return (text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            .replace('"', "&quot;").replace("'", "&#x27;"))


def write_map_page(path: Path, data: PageData, tiles: str | None = None,
                   attribution: str | None = None) -> Path:
    """Write the page atomically (a temporary file beside path, then a rename);
    RunError if it cannot be written."""
    path = Path(path)
    text = map_page_html(data, tiles, attribution)
    try:
        write_bytes_atomically(path, text.encode("utf-8"))
    except OSError as exc:
        raise RunError(f"could not write {path}: {exc.strerror or exc}") from exc
    return path
