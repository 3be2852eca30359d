"""Output: map layers by suffix (vector), QGIS styles (qgis), the HTML page (html), figures
(plots), pictures (viz); everything written atomically, layers in EPSG:4326."""

from geograph_cli.export.vector import (
    cameras_layer,
    detections_layer,
    layer_paths,
    objects_layer,
    points_layer,
    rays_layer,
    write_layers,
)

__all__ = [
    "cameras_layer",
    "detections_layer",
    "layer_paths",
    "objects_layer",
    "points_layer",
    "rays_layer",
    "write_layers",
]
