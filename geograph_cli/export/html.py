"""One self-contained HTML page of a map: Leaflet embedded, no server, no internet.

The page is built with ``folium-offline`` (folium with Leaflet's JS and CSS written into
the page instead of linked from a CDN) and one script of ours that draws the map's data,
embedded as JSON: objects as circles coloured by score (the QGIS style's bins, red low,
green high), cameras as small blue dots, and on a click on an object its popup
(attributes and the image crops of its detections, embedded as base64 JPEG) and its rays
(camera -> object lines). Basemap tiles are optional (a URL template such as
``https://tile.openstreetmap.org/{z}/{x}/{y}.png``); without them the page loads nothing
at all from anywhere, and a Content-Security-Policy in the page holds it to that.

``PAGE.html#object=ID`` opens with that object's popup and rays. The page reports its
own state in ``<body>``'s attributes for tests and scripts:
``data-gg-ready`` (the numbers drawn) once the data is on the map, ``data-gg-errors``
with any script error or blocked load.
"""

from __future__ import annotations

import json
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


def check_tiles(url: str | None) -> str | None:
    """A basemap URL template must be http(s) with {z}, {x} and {y}; UsageError if not."""
    if url is None:
        return None
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise UsageError(f"--tiles {url!r}: give an http(s) URL template")
    missing = [k for k in ("{z}", "{x}", "{y}") if k not in url]
    if missing:
        raise UsageError(f"--tiles {url!r}: the template lacks {', '.join(missing)}")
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
  var data = %(data)s;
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
      .bindTooltip(c.image + " (heading " + fmt(c.heading) + "\\u00b0)").addTo(cameras);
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


def map_page_html(data: PageData, tiles: str | None = None, attribution: str | None = None
                  ) -> str:
    """The page as one HTML string (see the module notes); tiles: a checked URL template."""
    import offlinefolium as folium
    from branca.element import Element, MacroElement
    from jinja2 import Template

    tiles = check_tiles(tiles)
    fmap = folium.Map(tiles=None, control_scale=True, max_zoom=22, zoom_control=True)
    # Leaflet alone: folium also embeds jQuery, Bootstrap and Font Awesome (for its own
    # popups and icons), whose CSS asks for font files the page does not have.
    fmap.default_js = [(n, u) for n, u in fmap.default_js if n == "leaflet"]
    fmap.default_css = [(n, u) for n, u in fmap.default_css if n == "leaflet_css"]
    image_src = "data:"
    if tiles:
        folium.TileLayer(tiles=tiles, attr=attribution or urlsplit(tiles).netloc,
                         max_zoom=22, max_native_zoom=19, name="basemap").add_to(fmap)
        parts = urlsplit(tiles)
        # The tile host may hold {s} subdomains: allow any subdomain of its parent.
        host = parts.netloc.replace("{s}.", "*.")
        image_src += f" {parts.scheme}://{host}"
    fmap.fit_bounds(_bounds(data))
    policy = (f"default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
              f"img-src {image_src}; font-src data:")
    root = fmap.get_root()
    root.header.add_child(Element(
        f'<meta http-equiv="Content-Security-Policy" content="{policy}">'), name="gg_csp",
        index=0)
    root.header.add_child(Element(_GUARD), name="gg_guard", index=1)
    root.header.add_child(Element(_CSS), name="gg_css")

    # The data goes in as a template variable, never into the template's own text.
    script = _SCRIPT % {
        "map": "{{ this._parent.get_name() }}", "data": "{{ this.payload }}",
        "edges": json.dumps(list(SCORE_EDGES)), "colours": json.dumps(list(SCORE_HEX)),
        "camera": CAMERA_HEX, "ray": RAY_HEX,
    }

    class _Data(MacroElement):
        _template = Template("{% macro script(this, kwargs) %}" + script + "{% endmacro %}")

        def __init__(self, payload: str) -> None:
            super().__init__()
            self.payload = payload

    _Data(_script_json({"title": data.title, "objects": data.objects,
                        "cameras": data.cameras, "meta": data.meta})).add_to(fmap)
    html = root.render()
    return html.replace("<head>", f"<head>\n<title>{_escape(data.title)}</title>", 1)


def _escape(text: str) -> str:
    return (text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            .replace('"', "&quot;"))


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
