"""Map output: vector layers (GeoPackage, GeoJSON) in EPSG:4326, written atomically."""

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
