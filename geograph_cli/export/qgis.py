"""QGIS layer styles for a map GeoPackage: the ``layer_styles`` table QGIS reads on open.

QGIS looks in a GeoPackage for a table ``layer_styles`` (f_table_catalog, f_table_schema,
f_table_name, f_geometry_column, styleName, styleQML, styleSLD, useAsDefault, description,
owner, ui, update_time) and applies the row with useAsDefault for a layer when it is
loaded. The styles here: ``objects`` graduated by score (red 0 -> green 1), and by class
as a second, non-default style (QGIS: Layer Properties > Style); ``detections``
categorised by class, with the ``image_path`` field shown as a photo in the feature form;
``cameras`` as triangles turned to their heading; ``rays`` as thin grey lines.

The QML is written by hand in the form QGIS 3 saves (each symbol layer with both the
``<Option>`` map of QGIS >= 3.26 and the ``<prop>`` list that older versions read).
``score_bin`` puts a score in the bins the graduated style draws, so a map's other
formats (KML) colour its features as QGIS does.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime, timezone
from xml.sax.saxutils import quoteattr

import numpy as np
import pandas as pd

# Okabe-Ito (colour-blind safe), as RGB: one colour per class, in class order.
CLASS_COLOURS = ((0, 114, 178), (213, 94, 0), (0, 158, 115), (204, 121, 167),
                 (230, 159, 0), (86, 180, 233), (240, 228, 66))
# Score bins and their colours (ColorBrewer RdYlGn, 5 classes).
SCORE_BINS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
SCORE_COLOURS = ((215, 25, 28), (253, 174, 97), (255, 255, 191), (166, 217, 106),
                 (26, 150, 65))
GEOMETRY_COLUMN = "geom"  # what GDAL's GeoPackage driver names the geometry column
STYLE_COLUMNS = ("f_table_catalog", "f_table_schema", "f_table_name", "f_geometry_column",
                 "styleName", "styleQML", "styleSLD", "useAsDefault", "description", "owner",
                 "ui", "update_time")


def _rgba(rgb: Sequence[int], alpha: int = 255) -> str:
    return f"{rgb[0]},{rgb[1]},{rgb[2]},{alpha}"


def _props(props: dict[str, str]) -> str:
    """A symbol layer's properties as QGIS 3 writes them (Option map + prop list)."""
    options = "".join(f'<Option name={quoteattr(k)} type="QString" value={quoteattr(v)}/>'
                      for k, v in props.items())
    legacy = "".join(f"<prop k={quoteattr(k)} v={quoteattr(v)}/>" for k, v in props.items())
    return f'<Option type="Map">{options}</Option>{legacy}'


def _rotation_by(field: str) -> str:
    """Data-defined marker angle from a field (degrees clockwise, as QGIS rotates)."""
    return ('<data_defined_properties><Option type="Map"><Option name="name" type="QString" '
            'value=""/><Option name="properties" type="Map"><Option name="angle" type="Map">'
            '<Option name="active" type="bool" value="true"/><Option name="field" '
            f'type="QString" value={quoteattr(field)}/><Option name="type" type="int" '
            'value="2"/></Option></Option><Option name="type" type="QString" '
            'value="collection"/></Option></data_defined_properties>')


def _marker(name: str, rgb: Sequence[int], shape: str = "circle", size: float = 3.0,
            rotate_by: str | None = None) -> str:
    props = {"name": shape, "color": _rgba(rgb), "outline_color": "35,35,35,255",
             "outline_width": "0.2", "outline_width_unit": "MM", "size": f"{size:g}",
             "size_unit": "MM", "angle": "0"}
    extra = _rotation_by(rotate_by) if rotate_by else ""
    return (f'<symbol type="marker" name={quoteattr(name)} alpha="1" clip_to_extent="1" '
            f'force_rhr="0"><layer class="SimpleMarker" pass="0" locked="0" enabled="1">'
            f"{_props(props)}{extra}</layer></symbol>")


def _line(name: str, rgb: Sequence[int], width: float = 0.26, alpha: int = 255) -> str:
    props = {"line_color": _rgba(rgb, alpha), "line_width": f"{width:g}",
             "line_width_unit": "MM", "line_style": "solid", "capstyle": "round"}
    return (f'<symbol type="line" name={quoteattr(name)} alpha="1" clip_to_extent="1" '
            f'force_rhr="0"><layer class="SimpleLine" pass="0" locked="0" enabled="1">'
            f"{_props(props)}</layer></symbol>")


def _document(renderer: str, fields: str = "") -> str:
    return ("<!DOCTYPE qgis PUBLIC 'http://mrcc.com/qgis.dtd' 'SYSTEM'>\n"
            '<qgis version="3.28.0" styleCategories="Symbology|Fields|Forms">'
            f"{renderer}{fields}</qgis>")


def score_bin(scores: object) -> np.ndarray:
    """The SCORE_BINS bin (0 to 4) of each score (N,), as QGIS's graduated renderer picks
    it: the first range holding the value, so an edge (0.2) falls in the lower bin; under
    0 or over 1 in the end bins; -1 for a missing score (NaN)."""
    values = np.asarray(scores, dtype=float).reshape(-1)
    bins = np.searchsorted(np.asarray(SCORE_BINS[1:-1]), values, side="left")
    return np.where(np.isnan(values), -1, bins).astype(np.int64)


def graduated_qml(field: str = "score") -> str:
    """Points coloured by a [0, 1] field in SCORE_BINS (red low, green high)."""
    ranges, symbols = [], []
    for i, (lo, hi) in enumerate(zip(SCORE_BINS[:-1], SCORE_BINS[1:], strict=True)):
        ranges.append(f'<range lower="{lo:g}" upper="{hi:g}" label="{lo:g} - {hi:g}" '
                      f'symbol="{i}" render="true"/>')
        symbols.append(_marker(str(i), SCORE_COLOURS[i], size=3.2))
    return _document(f'<renderer-v2 type="graduatedSymbol" attr={quoteattr(field)} '
                     'graduatedMethod="GraduatedColor" symbollevels="0" forceraster="0" '
                     f'enableorderby="0"><ranges>{"".join(ranges)}</ranges>'
                     f'<symbols>{"".join(symbols)}</symbols></renderer-v2>')


def categorised_qml(classes: Sequence[str], kind: str = "marker", field: str = "class",
                    image_field: str | None = None) -> str:
    """Features coloured by class (one CLASS_COLOURS entry per class, in order);
    image_field: a field shown as a photo in the feature form (QGIS's ExternalResource)."""
    categories, symbols = [], []
    for i, name in enumerate(classes):
        colour = CLASS_COLOURS[i % len(CLASS_COLOURS)]
        categories.append(f'<category value={quoteattr(name)} label={quoteattr(name)} '
                          f'symbol="{i}" render="true"/>')
        symbols.append(_marker(str(i), colour, size=2.0) if kind == "marker"
                       else _line(str(i), colour))
    fields = ""
    if image_field:
        fields = (f'<fieldConfiguration><field name={quoteattr(image_field)} '
                  'configurationFlags="None"><editWidget type="ExternalResource"><config>'
                  '<Option type="Map"><Option name="DocumentViewer" type="int" value="1"/>'
                  '<Option name="DocumentViewerHeight" type="int" value="0"/>'
                  '<Option name="DocumentViewerWidth" type="int" value="0"/>'
                  '<Option name="FileWidget" type="bool" value="true"/>'
                  '<Option name="FileWidgetButton" type="bool" value="true"/>'
                  '<Option name="RelativeStorage" type="int" value="0"/>'
                  '<Option name="StorageMode" type="int" value="0"/></Option></config>'
                  "</editWidget></field></fieldConfiguration>")
    return _document(f'<renderer-v2 type="categorizedSymbol" attr={quoteattr(field)} '
                     'symbollevels="0" forceraster="0" enableorderby="0">'
                     f'<categories>{"".join(categories)}</categories>'
                     f'<symbols>{"".join(symbols)}</symbols></renderer-v2>', fields)


def single_qml(symbol: str) -> str:
    """One symbol for every feature."""
    return _document('<renderer-v2 type="singleSymbol" symbollevels="0" forceraster="0" '
                     f'enableorderby="0"><symbols>{symbol}</symbols></renderer-v2>')


def map_styles(classes: Sequence[str]) -> dict[str, list[tuple[str, str, bool]]]:
    """layer -> [(style name, QML, use as default)] for the map's four layers."""
    return {
        "objects": [("score", graduated_qml("score"), True),
                    ("class", categorised_qml(classes), False)],
        "detections": [("class", categorised_qml(classes, image_field="image_path"), True)],
        "cameras": [("heading", single_qml(_marker("0", (60, 60, 60), "triangle", 2.6,
                                                   rotate_by="heading")), True)],
        "rays": [("rays", single_qml(_line("0", (120, 120, 120), 0.18, 160)), True)],
    }


def layer_styles_table(styles: dict[str, list[tuple[str, str, bool]]],
                       geometry_column: str = GEOMETRY_COLUMN,
                       now: datetime | None = None) -> pd.DataFrame:
    """The ``layer_styles`` table (one row per style) in the columns QGIS reads."""
    stamp = (now or datetime.now(timezone.utc)).strftime("%Y-%m-%dT%H:%M:%S")
    rows = [{"f_table_catalog": "", "f_table_schema": "", "f_table_name": layer,
             "f_geometry_column": geometry_column, "styleName": name, "styleQML": qml,
             "styleSLD": "", "useAsDefault": default,
             "description": f"GeoGraph style of the {layer} layer", "owner": "", "ui": "",
             "update_time": stamp}
            for layer, entries in styles.items() for name, qml, default in entries]
    return pd.DataFrame(rows, columns=list(STYLE_COLUMNS))


def meta_table(meta: dict[str, str]) -> pd.DataFrame:
    """A key/value attribute table (the map's provenance), as data/index.gpkg's ``meta``."""
    return pd.DataFrame({"key": list(meta), "value": [str(v) for v in meta.values()]})
