"""``geograph triangulate`` as a library: a bearings CSV -> a map file of objects.

``triangulate_run(bearings, out, params, truth, all_layers, overwrite, refine)`` reads the
observations (bearings.readers), maps them (bearings.triangulate.map_bearings_geo),
optionally refines cameras and objects jointly (bearings.refine, given refine params),
writes the objects, observations and rays layers to out (.gpkg / .geojson) and, given a
truth CSV, scores the objects against it (metrics.geo.map_metrics at 2, 4 and 8 m).
With refinement the observations sit at their refined camera positions (the CSV's beside
them, gps_lat / gps_lon) and the rays start there.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geograph_cli.bearings.readers import BearingTable, read_bearings_csv, read_points_csv
from geograph_cli.bearings.refine import BearingRefineParams, RefinedBearings, refine_bearing_map
from geograph_cli.bearings.triangulate import (
    NO_OBJECT,
    BearingParams,
    GeoBearingMap,
    Observations,
    map_bearings_geo,
)
from geograph_cli.metrics.geo import MapMetrics, map_metrics

LAYERS = ("objects", "observations", "rays")


@dataclass
class TriangulateRun:
    """What a run read, made and wrote; metrics None without a truth file, refined None
    without refinement (mapped is then the refined map)."""

    table: BearingTable
    mapped: GeoBearingMap
    written: list[Path]
    metrics: MapMetrics | None = None
    refined: RefinedBearings | None = None


def bearing_layers(table: BearingTable, mapped: GeoBearingMap, params: BearingParams,
                   refined: RefinedBearings | None = None) -> dict[str, Any]:
    """objects, observations (at the camera) and rays (camera -> object, or to the depth /
    the maximum range for a ray left unused), GeoDataFrames in EPSG:4326. With refined,
    cameras sit at their refined positions and the observations carry gps_lat, gps_lon,
    shift_m, heading_shift_deg, residual_sigma and outlier."""
    from geograph_cli.export import objects_layer, points_layer, rays_layer

    result, frame = mapped.result, mapped.frame
    objects = objects_layer(mapped.lat, mapped.lon, result.score, result.n_views,
                            result.uncertainty_m)
    cam_lat, cam_lon = table.lat, table.lon
    columns = {"line": table.line, "camera": table.camera, "bearing": table.bearing_deg,
               "depth": table.depth, "object_id": result.assignment}
    b = np.radians(table.bearing_deg)
    if refined is None:
        cam_e, cam_n = frame.to_local(table.lat, table.lon)
    else:
        cam_e, cam_n = refined.east, refined.north
        cam_lat, cam_lon = (np.atleast_1d(v) for v in frame.to_geo(cam_e, cam_n))
        columns.update({"gps_lat": table.lat, "gps_lon": table.lon,
                        "shift_m": refined.shift_m,
                        "heading_shift_deg": refined.heading_shift_deg,
                        "residual_sigma": refined.residual_sigma,
                        "outlier": refined.outlier.astype(np.int64)})
        b = b + np.radians(refined.heading_shift_deg)
    observations = points_layer(cam_lat, cam_lon, columns)
    reach = np.where(np.isfinite(table.depth),
                     np.minimum(table.depth * params.depth_scale, params.max_range_m),
                     params.max_range_m)
    end_e, end_n = cam_e + reach * np.sin(b), cam_n + reach * np.cos(b)
    assigned = result.assignment != NO_OBJECT
    end_e[assigned] = result.east[result.assignment[assigned]]
    end_n[assigned] = result.north[result.assignment[assigned]]
    end_lat, end_lon = frame.to_geo(end_e, end_n)
    rays = rays_layer(cam_lat, cam_lon, end_lat, end_lon, result.assignment,
                      {"line": table.line, "bearing": table.bearing_deg})
    return {"objects": objects, "observations": observations, "rays": rays}


def refine_geo_map(table: BearingTable, mapped: GeoBearingMap, params: BearingParams,
                   refine: BearingRefineParams) -> tuple[GeoBearingMap, RefinedBearings]:
    """Refine a triangulated map in its local frame (bearings.refine); the refined map."""
    frame = mapped.frame
    east, north = frame.to_local(table.lat, table.lon)
    obs = Observations.from_arrays(east, north, table.bearing_deg, table.depth, table.camera)
    refined = refine_bearing_map(obs, mapped.result, params, refine)
    lat, lon = frame.to_geo(refined.result.east, refined.result.north)
    return GeoBearingMap(refined.result, np.atleast_1d(lat), np.atleast_1d(lon),
                         frame), refined


def triangulate_run(bearings: Path, out: Path, params: BearingParams,
                    truth: Path | None = None, all_layers: bool = False,
                    overwrite: bool = False,
                    refine: BearingRefineParams | None = None) -> TriangulateRun:
    """See the module notes; DataError naming the file for a bad CSV."""
    from geograph_cli.export import write_layers

    table = read_bearings_csv(bearings)
    true_objects = read_points_csv(truth) if truth is not None else None
    mapped = map_bearings_geo(table.lat, table.lon, table.bearing_deg, table.depth,
                              table.camera, params)
    refined = None
    if refine is not None:
        mapped, refined = refine_geo_map(table, mapped, params, refine)
    written = write_layers(out, bearing_layers(table, mapped, params, refined),
                           overwrite=overwrite, all_layers=all_layers)
    metrics = None
    if true_objects is not None:
        metrics = map_metrics(mapped.lat, mapped.lon, mapped.result.score, true_objects.lat,
                              true_objects.lon, true_objects.difficult)
    return TriangulateRun(table, mapped, written, metrics, refined)
