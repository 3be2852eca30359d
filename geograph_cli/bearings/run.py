"""``geograph triangulate`` as a library: a bearings CSV -> a map file of objects.

``triangulate_run(bearings, out, params, truth, all_layers, overwrite)`` reads the
observations (bearings.readers), maps them (bearings.triangulate.map_bearings_geo), writes
the objects, observations and rays layers to out (.gpkg / .geojson) and, given a truth CSV,
scores the objects against it (metrics.geo.map_metrics at 2, 4 and 8 m).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geograph_cli.bearings.readers import BearingTable, read_bearings_csv, read_points_csv
from geograph_cli.bearings.triangulate import (
    NO_OBJECT,
    BearingParams,
    GeoBearingMap,
    map_bearings_geo,
)
from geograph_cli.metrics.geo import MapMetrics, map_metrics

LAYERS = ("objects", "observations", "rays")


@dataclass
class TriangulateRun:
    """What a run read, made and wrote; metrics None without a truth file."""

    table: BearingTable
    mapped: GeoBearingMap
    written: list[Path]
    metrics: MapMetrics | None = None


def bearing_layers(table: BearingTable, mapped: GeoBearingMap, params: BearingParams
                   ) -> dict[str, Any]:
    """objects, observations (at the camera) and rays (camera -> object, or to the depth /
    the maximum range for a ray left unused), GeoDataFrames in EPSG:4326."""
    from geograph_cli.export import objects_layer, points_layer, rays_layer

    result, frame = mapped.result, mapped.frame
    objects = objects_layer(mapped.lat, mapped.lon, result.score, result.n_views,
                            result.uncertainty_m)
    observations = points_layer(table.lat, table.lon, {
        "line": table.line, "camera": table.camera, "bearing": table.bearing_deg,
        "depth": table.depth, "object_id": result.assignment})
    cam_e, cam_n = frame.to_local(table.lat, table.lon)
    b = np.radians(table.bearing_deg)
    reach = np.where(np.isfinite(table.depth),
                     np.minimum(table.depth * params.depth_scale, params.max_range_m),
                     params.max_range_m)
    end_e, end_n = cam_e + reach * np.sin(b), cam_n + reach * np.cos(b)
    assigned = result.assignment != NO_OBJECT
    end_e[assigned] = result.east[result.assignment[assigned]]
    end_n[assigned] = result.north[result.assignment[assigned]]
    end_lat, end_lon = frame.to_geo(end_e, end_n)
    rays = rays_layer(table.lat, table.lon, end_lat, end_lon, result.assignment,
                      {"line": table.line, "bearing": table.bearing_deg})
    return {"objects": objects, "observations": observations, "rays": rays}


def triangulate_run(bearings: Path, out: Path, params: BearingParams,
                    truth: Path | None = None, all_layers: bool = False,
                    overwrite: bool = False) -> TriangulateRun:
    """See the module notes; DataError naming the file for a bad CSV."""
    from geograph_cli.export import write_layers

    table = read_bearings_csv(bearings)
    true_objects = read_points_csv(truth) if truth is not None else None
    mapped = map_bearings_geo(table.lat, table.lon, table.bearing_deg, table.depth,
                              table.camera, params)
    written = write_layers(out, bearing_layers(table, mapped, params), overwrite=overwrite,
                           all_layers=all_layers)
    metrics = None
    if true_objects is not None:
        metrics = map_metrics(mapped.lat, mapped.lon, mapped.result.score, true_objects.lat,
                              true_objects.lon, true_objects.difficult)
    return TriangulateRun(table, mapped, written, metrics)
