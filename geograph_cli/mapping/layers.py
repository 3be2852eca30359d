"""A map run's result as export layers (GeoDataFrames, EPSG:4326)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from geograph_cli.mapping.result import MapResult


def map_layers(result: MapResult) -> dict[str, Any]:
    """The objects, detections, cameras and rays layers (GeoDataFrames, EPSG:4326), each
    carrying its column descriptions (export.vector.DESCRIPTIONS_ATTR)."""
    from geograph_cli.export.vector import (
        COLUMN_DESCRIPTIONS,
        DESCRIPTIONS_ATTR,
        cameras_layer,
        detections_layer,
        objects_layer,
        rays_layer,
    )

    f, frame, images, table = result.fused, result.frame, result.images, result.table
    names = np.array(result.classes, dtype=object)
    obj_lat, obj_lon = frame.to_geo(f.east, f.north) if len(f.east) else (np.zeros(0),
                                                                           np.zeros(0))
    obj_lat, obj_lon = np.atleast_1d(obj_lat), np.atleast_1d(obj_lon)
    extra = {name: getattr(f, name) for name in ("expected_views", "residual_m",
                                                 "detection_score")
             if getattr(f, name) is not None}
    objects = objects_layer(obj_lat, obj_lon, f.score, f.n_views, f.uncertainty_m,
                            names[f.class_index] if len(f.east) else [], np.arange(len(f.east)),
                            extra)
    det_lat, det_lon = frame.to_geo(result.places.pos[:, 0], result.places.pos[:, 1]) \
        if len(table) else (np.zeros(0), np.zeros(0))
    det_images = [images.ids[i] for i in table.image]
    # An absolute path, so QGIS (and geograph view) can open the photo wherever the map is.
    paths = [str(Path(p).resolve()) for p in images.paths]
    detections = detections_layer(det_images, table.boxes_image, table.score, result.labels,
                                  np.atleast_1d(det_lat), np.atleast_1d(det_lon),
                                  names[table.label] if len(table) else [],
                                  {"image_path": np.array([paths[i] for i in table.image],
                                                          dtype=object)})
    ok = np.flatnonzero(result.ok_image)
    cam_lat, cam_lon, heading = images.lat, images.lon, images.heading_deg
    extra = None
    refined = result.camera_shift_m is not None and result.heading_shift_deg is not None
    if refined or images.gps_lat is not None:
        # Cameras where the map put them (track smoothing, then refinement), beside the
        # GPS fixes as read.
        n = len(images)
        shift = result.camera_shift_m if refined else np.zeros((n, 2))
        turn = result.heading_shift_deg if refined else np.zeros(n)
        east, north = frame.to_local(images.lat, images.lon)
        cam_e, cam_n = np.atleast_1d(east) + shift[:, 0], np.atleast_1d(north) + shift[:, 1]
        cam_lat, cam_lon = frame.to_geo(cam_e, cam_n)
        cam_lat, cam_lon = np.atleast_1d(cam_lat), np.atleast_1d(cam_lon)
        heading = (images.heading_deg + turn) % 360.0
        gps_lat, gps_lon = images.fixes()
        gps_e, gps_n = frame.to_local(gps_lat, gps_lon)
        extra = {"gps_lat": gps_lat[ok], "gps_lon": gps_lon[ok],
                 "gps_heading": images.heading_deg[ok],
                 "shift_m": np.hypot(cam_e - np.atleast_1d(gps_e),
                                     cam_n - np.atleast_1d(gps_n))[ok],
                 "heading_shift_deg": turn[ok]}
    cameras = cameras_layer(cam_lat[ok], cam_lon[ok], heading[ok],
                            [images.ids[i] for i in ok], extra)
    has_obj = result.labels >= 0
    rays = rays_layer(cam_lat[table.image[has_obj]], cam_lon[table.image[has_obj]],
                      obj_lat[result.labels[has_obj]], obj_lon[result.labels[has_obj]],
                      result.labels[has_obj],
                      {"image": np.array([images.ids[i] for i in table.image[has_obj]],
                                         dtype=object),
                       "bearing_deg": result.places.bearing_deg[has_obj]})
    layers = {"objects": objects, "detections": detections, "cameras": cameras, "rays": rays}
    for name, layer in layers.items():  # what a GeoPackage's gpkg_data_columns says of them
        layer.attrs[DESCRIPTIONS_ATTR] = COLUMN_DESCRIPTIONS[name]
    return layers
