"""Where the map's error comes from: the default map beside two oracles, on the same detections.

Each city of ``fresh_cities.py`` is detected once (cached under --work) and mapped three
ways, all with the same detector output, fusion, refinement and scoring:

- *defaults*: the defaults;
- *true poses for association*: the association's geometry is scored on every view's
  place moved to its camera's true pose (``truth/cameras.csv``), the GNN's scores as
  usual, one round; everything after association (fusion, refinement from the GPS poses)
  as by default;
- *true association*: every detection matched to an annotated box (IoU >= 0.5) is one
  object with the other views of its tree, the rest are left alone (dropped by
  ``--min-views``); then fusion and refinement as by default;
- *true poses*: the whole map made on the cameras' true positions and headings (priors of
  5 cm and 0.05 degrees, no track smoothing): what the detector's views give where the
  poses are known;
- *true poses and association*: both.

Per city: the association's pairwise precision / recall / F1 over the detections matched
to a labelled tree (a pair is right when both views are of one tree), the camera error
after refinement (mean over camera pairs closer than 30 m of |error_i - error_j|, metres:
what association needs; a shift common to all cameras does not count), and the map's F1 at
2 and 4 m and mean error like ``geograph eval --haversine``. Not a test; run:

    python benchmarks/map_oracles.py --work /tmp/fresh
    python benchmarks/map_oracles.py --work /tmp/fresh --cities s7 s21
"""

from __future__ import annotations

import argparse
import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from fresh_cities import CITIES, prepared_city
from map_sweep import detect_once, map_result, score_objects
from scipy.spatial import cKDTree

from geograph_cli.data.index import PreparedDataset
from geograph_cli.evaluation.map import truth_objects
from geograph_cli.evaluation.scene import match_detections
from geograph_cli.geometry import LocalFrame
from geograph_cli.mapping.associate import GeometryEdgeScorer, ModelEdgeScorer, combined_scorer
from geograph_cli.mapping.detect import DetectionTable, MapImages
from geograph_cli.mapping.layers import map_layers
from geograph_cli.mapping.localize import DetectionPlaces, localise_detections
from geograph_cli.mapping.result import MapResult
from geograph_cli.model.reference import REFERENCE_MODEL

PAIR_RADIUS_M = 30.0  # camera pairs compared for the relative camera error


def detection_trees(dataset: PreparedDataset, images: MapImages, table: DetectionTable
                    ) -> np.ndarray:
    """(N,) the labelled tree (instance id) each detection's box matches at IoU >= 0.5;
    -1 for a box of an unlabelled object, -2 for no annotated box."""
    out = np.full(len(table), -2, dtype=np.int64)
    for k, image_id in enumerate(images.ids):
        rows = np.flatnonzero(table.image == k)
        anns = dataset.annotations.get(image_id, [])
        if len(rows) == 0 or not anns:
            continue
        gt = np.array([a.box for a in anns], dtype=float)
        hit = match_detections(table.boxes_image[rows], table.score[rows], gt)
        ids = np.array([a.instance_id for a in anns], dtype=np.int64)
        out[rows[hit >= 0]] = np.maximum(ids[hit[hit >= 0]], -1)
    return out


def true_poses(city: Path, images: MapImages, frame: LocalFrame
               ) -> tuple[np.ndarray, np.ndarray]:
    """Per image (M,): the true camera position (M, 2) metres in the map frame and the
    true heading (M,) degrees, from the city's truth/cameras.csv."""
    with (city / "truth" / "cameras.csv").open() as fh:
        rows = {r["image_id"]: r for r in csv.DictReader(fh)}
    lat = np.array([float(rows[i]["lat"]) for i in images.ids])
    lon = np.array([float(rows[i]["lon"]) for i in images.ids])
    east, north = frame.to_local(lat, lon)
    heading = np.array([float(rows[i]["heading_deg"]) for i in images.ids])
    return np.stack([east, north], axis=1), heading


def places_on_poses(places: DetectionPlaces, image: np.ndarray, cam_pos: np.ndarray,
                    heading_shift_deg: np.ndarray) -> DetectionPlaces:
    """Each view's place carried with its camera to cam_pos (M, 2) and turned clockwise
    by heading_shift_deg (M,) about it."""
    return places.moved(cam_pos[image] - places.cam, heading_shift_deg[image])


class TreeScorer:
    """Edge probabilities from the truth: 1 for two views of one labelled tree, else 0."""

    def __init__(self, trees: np.ndarray) -> None:
        self.trees = trees

    def __call__(self, scenes: list[np.ndarray]) -> list[np.ndarray]:
        out = []
        for dets in scenes:
            t = self.trees[dets]
            out.append(((t[:, None] == t[None, :]) & (t[:, None] >= 0)).astype(float))
        return out


def pair_quality(labels: np.ndarray, trees: np.ndarray) -> tuple[float, float, float]:
    """Pairwise precision, recall, F1 of an association (labels (N,), -1 none) over the
    detections of labelled trees (trees (N,) >= 0)."""
    keep = trees >= 0
    lab, tree = labels[keep], trees[keep]

    def pairs(counts: np.ndarray) -> float:
        return float((counts * (counts - 1) / 2).sum())

    inside = lab >= 0
    _, both = np.unique(np.stack([lab[inside], tree[inside]], 1), axis=0, return_counts=True)
    _, per_object = np.unique(lab[inside], return_counts=True)
    _, per_tree = np.unique(tree, return_counts=True)
    right, linked, true = pairs(both), pairs(per_object), pairs(per_tree)
    p = right / linked if linked else 0.0
    r = right / true if true else 0.0
    return p, r, (2 * p * r / (p + r) if p + r else 0.0)


def relative_camera_error(result: MapResult, true_pos: np.ndarray) -> float:
    """Mean |error_i - error_j| (metres) over camera pairs closer than PAIR_RADIUS_M, with
    error = refined (or GPS) position - true position."""
    east, north = result.frame.to_local(result.images.lat, result.images.lon)
    pos = np.stack([east, north], axis=1)
    if result.camera_shift_m is not None:
        pos = pos + result.camera_shift_m
    err = pos - true_pos
    pairs = cKDTree(true_pos).query_pairs(PAIR_RADIUS_M, output_type="ndarray")
    return float(np.linalg.norm(err[pairs[:, 0]] - err[pairs[:, 1]], axis=1).mean())


def detected_city(work: Path, name: str, synth_args: list[str], model: Path) -> tuple:
    """A city of fresh_cities.py made and detected once (cached under work): the loaded
    model, map input, MapImages, detection chunks, PreparedDataset and TruthObjects."""
    data = prepared_city(work, name, synth_args)
    loaded, inputs, images, chunks = detect_once(model, data, None,
                                                 work / f"{name.split()[0]}_detections.pkl")
    dataset = PreparedDataset.open(data)
    return loaded, inputs, images, chunks, dataset, truth_objects(dataset, None)


def city_rows(work: Path, name: str, synth_args: list[str], model: Path
              ) -> dict[str, list[float]]:
    """One city's row per variant: pair P, R, F1, camera error (m), F1@2 m, F1@4 m, MAE."""
    slug = name.split()[0]
    loaded, inputs, images, chunks, dataset, truth = detected_city(work, name, synth_args,
                                                                   model)
    net = loaded.model
    found: dict[str, np.ndarray] = {}

    def trees_of(table: DetectionTable) -> np.ndarray:
        # Every variant maps the same cached detections: one matching serves all three.
        if "trees" not in found:
            found["trees"] = detection_trees(dataset, images, table)
        return found["trees"]

    def on_true_poses(table, frame):  # noqa: ANN001, ANN202
        true_pos, true_heading = true_poses(work / slug, images, frame)
        turn = (true_heading - images.heading_deg + 180.0) % 360.0 - 180.0
        places = places_on_poses(localise_detections(net, images, table, frame), table.image,
                                 true_pos, turn)
        geometry = GeometryEdgeScorer(places.pos, places.cam, table.image)
        return combined_scorer(ModelEdgeScorer(net, images, table, frame), geometry, "mean")

    def tree_scorer(table, frame):  # noqa: ANN001, ANN202
        return TreeScorer(trees_of(table))

    frame = LocalFrame.around(images.lat, images.lon)
    true_pos, true_heading = true_poses(work / slug, images, frame)
    true_lat, true_lon = frame.to_geo(true_pos[:, 0], true_pos[:, 1])
    posed = replace(images, lat=np.asarray(true_lat), lon=np.asarray(true_lon),
                    heading_deg=true_heading)
    exact = {"gps_sigma_m": 0.05, "heading_sigma_deg": 0.05, "smooth_track": False}
    variants = {
        "defaults": ({}, None, images),
        "true poses for association": ({"edges": "gnn"}, on_true_poses, images),
        "true association": ({"edges": "gnn"}, tree_scorer, images),
        "true poses": (exact, None, posed),
        "true poses and association": ({**exact, "edges": "gnn"}, tree_scorer, posed),
    }
    rows = {}
    for vname, (fields, scorer_for, posed_images) in variants.items():
        result = map_result(loaded, inputs, posed_images, chunks, fields, scorer_for)
        p, r, f = pair_quality(result.labels, trees_of(result.table))
        true_pos, _ = true_poses(work / slug, images, result.frame)
        m = score_objects(map_layers(result)["objects"], truth, model)
        by = {t.max_dist_m: t for t in m.thresholds}
        rows[vname] = [p, r, f, relative_camera_error(result, true_pos), by[2.0].f1,
                       by[4.0].f1, m.error.mean_m]
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for cities and caches")
    ap.add_argument("--model", type=Path, default=REFERENCE_MODEL)
    ap.add_argument("--cities", nargs="*", help="city names' first words (default: all)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print("| variant | city | association pair P / R / F1 | camera error m | F1 @2 m | "
          "F1 @4 m | MAE m |")
    print("|---|---|---|---|---|---|---|")
    table: dict[str, list[list[float]]] = {}
    for name, synth_args in CITIES.items():
        if args.cities and name.split()[0] not in args.cities:
            continue
        for vname, (p, r, f, cam, f2, f4, mae) in city_rows(args.work, name, synth_args,
                                                            args.model).items():
            table.setdefault(vname, []).append([p, r, f, cam, f2, f4, mae])
            print(f"| {vname} | {name} | {p:.2f} / {r:.2f} / {f:.2f} | {cam:.2f} | {f2:.2f} | "
                  f"{f4:.2f} | {mae:.2f} |", flush=True)
    for vname, part in table.items():
        mean = np.mean(part, axis=0)
        print(f"| **{vname}** | mean of {len(part)} | {mean[0]:.2f} / {mean[1]:.2f} / "
              f"{mean[2]:.3f} | {mean[3]:.2f} | {mean[4]:.3f} | {mean[5]:.3f} | "
              f"{mean[6]:.2f} |", flush=True)


if __name__ == "__main__":
    main()
