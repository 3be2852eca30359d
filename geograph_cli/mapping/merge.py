"""City scale: merge the objects of overlapping scenes, then fuse each object's views.

Scenes overlap, so one tree is found in several scenes, each time as a group of
detections. Two scene objects that share a detection are one map object; then objects of
one class closer than a radius are one too. Both merges respect cannot-link: a map object
never holds two different detections of the same image.

All positions are (east, north) metres in one metric frame for the whole map.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from geograph_cli.geometry import triangulate_rays

# Objects of one class nearer than this that are seldom seen together are one object that
# association split (join_split_objects): kerb trees stand 4 m apart or more, and one tree's
# two halves lie within their own uncertainty of each other after refinement. Measured at
# 1.5-3 m on the fresh cities (docs/results-synthetic.md).
JOIN_RADIUS_M = 2.0

if TYPE_CHECKING:
    from geograph_cli.mapping.detect import DetectionTable
    from geograph_cli.mapping.localize import DetectionPlaces


class _CannotLinkUnion:
    """Union-find over detections whose sets remember the images they hold."""

    def __init__(self, det_image: np.ndarray) -> None:
        n = len(det_image)
        self.parent = np.arange(n)
        self.images: list[set[int]] = [{int(i)} for i in det_image]

    def find(self, a: int) -> int:
        root = a
        while self.parent[root] != root:
            root = int(self.parent[root])
        while self.parent[a] != root:  # path compression
            self.parent[a], a = root, int(self.parent[a])
        return root

    def union(self, a: int, b: int) -> bool:
        """Join the sets of a and b unless they share an image; True if joined (or same)."""
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return True
        if self.images[ra] & self.images[rb]:
            return False
        if len(self.images[ra]) < len(self.images[rb]):
            ra, rb = rb, ra
        self.parent[rb] = ra
        self.images[ra] |= self.images[rb]
        self.images[rb] = set()
        return True


def merge_scene_objects(groups: Sequence[np.ndarray], group_score: np.ndarray,
                        det_image: np.ndarray, det_class: np.ndarray, det_pos: np.ndarray,
                        merge_radius_m: float = 1.5) -> np.ndarray:
    """One map-object label per detection (-1 for detections in no group).

    groups: each scene object's detection indices into the detection table (N rows);
    group_score: (G,) used to order merges, strongest first; det_image: (N,) image index;
    det_class: (N,) class index; det_pos: (N, 2) per-view position, metres.
    Step 1 joins groups that share detections; step 2 joins objects of one class whose
    mean positions lie within merge_radius_m, closest pairs first. A join that would put
    two detections of one image together is refused.
    """
    n = len(det_image)
    uf = _CannotLinkUnion(np.asarray(det_image))
    in_group = np.zeros(n, dtype=bool)
    for g in np.argsort(-np.asarray(group_score), kind="stable"):
        members = np.asarray(groups[g], dtype=int)
        if len(members) == 0:
            continue
        in_group[members] = True
        anchor = int(members[0])
        for m in members[1:]:
            uf.union(anchor, int(m))
    roots = np.array([uf.find(i) for i in range(n)])
    _merge_close_objects(uf, roots, in_group, np.asarray(det_class), np.asarray(det_pos),
                         merge_radius_m)
    roots = np.array([uf.find(i) for i in range(n)])
    labels = np.full(n, -1, dtype=int)
    _, dense = np.unique(roots[in_group], return_inverse=True)
    labels[in_group] = dense
    return labels


def _merge_close_objects(uf: _CannotLinkUnion, roots: np.ndarray, in_group: np.ndarray,
                         det_class: np.ndarray, det_pos: np.ndarray, radius: float) -> None:
    """Join same-class objects whose mean positions are within radius, closest first."""
    obj_roots = np.unique(roots[in_group])
    if len(obj_roots) < 2 or radius <= 0:
        return
    index = {r: k for k, r in enumerate(obj_roots)}
    members = np.array([index[r] for r in roots[in_group]])
    sums = np.zeros((len(obj_roots), 2))
    np.add.at(sums, members, det_pos[in_group])
    counts = np.bincount(members, minlength=len(obj_roots))
    centres = sums / counts[:, None]
    obj_class = np.zeros(len(obj_roots), dtype=int)
    obj_class[members] = det_class[in_group]
    pairs = cKDTree(centres).query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return
    pairs = pairs[obj_class[pairs[:, 0]] == obj_class[pairs[:, 1]]]
    dist = np.linalg.norm(centres[pairs[:, 0]] - centres[pairs[:, 1]], axis=1)
    for a, b in pairs[np.argsort(dist, kind="stable")]:
        uf.union(int(obj_roots[a]), int(obj_roots[b]))


@dataclass
class FusedObjects:
    """One row per map object: position (east, north) metres, uncertainty_m (1-sigma
    radial), n_views (distinct images), score (mean detection score until evidence
    scoring replaces it), class index, triangulated (whether the bearing rays took part),
    and from evidence scoring: expected_views (cameras that should see it), residual_m
    (RMS distance to its rays) and detection_score (the mean detection score)."""

    east: np.ndarray
    north: np.ndarray
    uncertainty_m: np.ndarray
    n_views: np.ndarray
    score: np.ndarray
    class_index: np.ndarray
    triangulated: np.ndarray
    expected_views: np.ndarray | None = None
    residual_m: np.ndarray | None = None
    detection_score: np.ndarray | None = None

    def take(self, keep: np.ndarray) -> FusedObjects:
        """The objects at indices / mask keep, in that order."""
        return FusedObjects(*(None if getattr(self, f.name) is None
                              else getattr(self, f.name)[keep] for f in fields(self)))


def view_covariance(cam: np.ndarray, pos: np.ndarray, range_sigma_frac: float,
                    bearing_sigma_deg: float) -> np.ndarray:
    """(N, 2, 2) covariance of per-view positions: range error along the ray, bearing
    error across it, both growing with the range from the camera (metres)."""
    d = pos - cam
    dist = np.linalg.norm(d, axis=1)
    rng = np.maximum(dist, 1.0)
    # A point at the camera has no ray direction: any unit vector gives the (isotropic
    # at 1 m) covariance a full rank.
    u = np.where(dist[:, None] > 1e-9, d / np.maximum(dist, 1e-9)[:, None], [0.0, 1.0])
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)
    s_along = (range_sigma_frac * rng) ** 2
    s_across = (np.radians(bearing_sigma_deg) * rng) ** 2
    return (s_along[:, None, None] * u[:, :, None] * u[:, None, :]
            + s_across[:, None, None] * v[:, :, None] * v[:, None, :])


def fuse_objects(labels: np.ndarray, det_pos: np.ndarray, det_cam: np.ndarray,
                 det_bearing_deg: np.ndarray, det_score: np.ndarray, det_class: np.ndarray,
                 det_image: np.ndarray, range_sigma_frac: float = 0.15,
                 bearing_sigma_deg: float = 1.5) -> FusedObjects:
    """Fuse each object's per-view positions with the triangulation of its bearing rays.

    The per-view (refined flat-ground) positions combine by information (inverse
    covariance) weighting; with two or more views whose rays intersect well, the
    least-squares triangulation joins in with its own covariance. uncertainty_m is
    sqrt(trace) of the fused covariance. labels: (N,) object per detection, -1 for none.
    """
    n_obj = int(labels.max()) + 1 if len(labels) and labels.max() >= 0 else 0
    out = {k: np.zeros(n_obj) for k in ("east", "north", "uncertainty_m", "score")}
    n_views = np.zeros(n_obj, dtype=int)
    cls = np.zeros(n_obj, dtype=int)
    tri = np.zeros(n_obj, dtype=bool)
    cov_all = view_covariance(det_cam, det_pos, range_sigma_frac, bearing_sigma_deg)
    order = np.argsort(labels, kind="stable")
    starts = np.searchsorted(labels[order], np.arange(n_obj + 1))
    for k in range(n_obj):
        idx = order[starts[k]:starts[k + 1]]
        view_info = np.linalg.inv(cov_all[idx])
        info = view_info.sum(axis=0)
        vec = np.einsum("nij,nj->i", view_info, det_pos[idx])
        if len(np.unique(det_image[idx])) >= 2:
            t = triangulate_rays(det_cam[idx], det_bearing_deg[idx], bearing_sigma_deg)
            if t.ok:
                t_info = np.linalg.inv(t.covariance)
                info = info + t_info
                vec = vec + t_info @ np.array([t.east, t.north])
                tri[k] = True
        cov = np.linalg.inv(info)
        p = cov @ vec
        out["east"][k], out["north"][k] = p
        out["uncertainty_m"][k] = float(np.sqrt(np.trace(cov)))
        out["score"][k] = float(np.mean(det_score[idx]))
        n_views[k] = len(np.unique(det_image[idx]))
        cls[k] = int(np.bincount(det_class[idx]).argmax())
    return FusedObjects(out["east"], out["north"], out["uncertainty_m"], n_views, out["score"],
                        cls, tri)


def merge_and_fuse(groups: list[np.ndarray], group_score: np.ndarray, table: DetectionTable,
                   places: DetectionPlaces, merge_radius_m: float
                   ) -> tuple[np.ndarray, FusedObjects]:
    """Stage C: map object per detection and the fused objects."""
    labels = merge_scene_objects(groups, group_score, table.image, table.label, places.pos,
                                 merge_radius_m)
    fused = fuse_objects(labels, places.pos, places.cam, places.bearing_deg, table.score,
                         table.label, table.image)
    return labels, fused


def join_split_objects(labels: np.ndarray, obj_pos: np.ndarray, obj_class: np.ndarray,
                       det_image: np.ndarray, det_cam: np.ndarray, det_bearing_deg: np.ndarray,
                       radius_m: float, max_shared: float = 0.5) -> np.ndarray:
    """Objects that association split, joined: new labels (N,), objects renumbered 0..k-1.

    Two objects of one class whose (view-weighted) centres lie within radius_m are one
    object when they are seen together in at most max_shared of the images of the smaller
    (two different things side by side, a sign under another or two crowns, are seen
    together in most of their images; one tree split in two is not), closest pairs
    first, each join judged on the groups as they stand. Where a joined object has two
    detections in one image, the one whose bearing misses the joined centre least stays
    and the other leaves (label -1). labels (N,) object per detection (-1 none); obj_pos
    (K, 2) metres; obj_class (K,); det_image (N,); det_cam (N, 2) metres; det_bearing_deg
    (N,) clockwise from north.
    """
    labels = np.asarray(labels, dtype=np.int64)
    k = len(obj_pos)
    if k < 2 or radius_m <= 0:
        return labels
    pairs = cKDTree(obj_pos).query_pairs(radius_m, output_type="ndarray")
    pairs = pairs[obj_class[pairs[:, 0]] == obj_class[pairs[:, 1]]] if len(pairs) else pairs
    if not len(pairs):
        return labels
    has = labels >= 0
    images = [set() for _ in range(k)]
    for obj, img in zip(labels[has].tolist(), det_image[has].tolist(), strict=True):
        images[obj].add(img)
    weight = np.array([max(len(s), 1) for s in images], dtype=float)
    centre = obj_pos.astype(float) * weight[:, None]  # running sums: centre / weight
    parent = np.arange(k)

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = int(parent[a])
        return a

    dist = np.linalg.norm(obj_pos[pairs[:, 0]] - obj_pos[pairs[:, 1]], axis=1)
    joined = False
    for a, b in pairs[np.argsort(dist, kind="stable")].tolist():
        ra, rb = find(a), find(b)
        if ra == rb:
            continue
        gap = np.linalg.norm(centre[ra] / weight[ra] - centre[rb] / weight[rb])
        shared = len(images[ra] & images[rb])
        if gap > radius_m or shared > max_shared * min(len(images[ra]), len(images[rb])):
            continue
        parent[rb] = ra
        images[ra] |= images[rb]
        centre[ra] += centre[rb]
        weight[ra] += weight[rb]
        joined = True
    if not joined:
        return labels
    root = np.array([find(i) for i in range(k)])
    out = np.where(has, root[np.maximum(labels, 0)], -1)
    # In an image the joined object saw twice, the detection nearer its centre in bearing
    # stays: the other is the neighbour or the second box that split it.
    rows = np.flatnonzero(out >= 0)
    target = centre[out[rows]] / weight[out[rows], None]
    d = target - det_cam[rows]
    miss = np.abs((np.degrees(np.arctan2(d[:, 0], d[:, 1])) - det_bearing_deg[rows]
                   + 180.0) % 360.0 - 180.0)
    order = np.lexsort((miss, det_image[rows], out[rows]))
    key = np.stack([out[rows][order], det_image[rows][order]], axis=1)
    repeat = np.r_[False, np.all(key[1:] == key[:-1], axis=1)]
    out[rows[order[repeat]]] = -1
    _, dense = np.unique(out[out >= 0], return_inverse=True)
    out[out >= 0] = dense
    return out.astype(np.int64)


@dataclass
class JoinedObjects:
    """labels (N,) and fused objects after join_and_refit; released: detections that left
    their object (its image held twice)."""

    labels: np.ndarray
    fused: FusedObjects
    released: int


def join_and_refit(labels: np.ndarray, fused: FusedObjects, det_pos: np.ndarray,
                   det_cam: np.ndarray, det_bearing_deg: np.ndarray, det_score: np.ndarray,
                   det_class: np.ndarray, det_image: np.ndarray, radius_m: float
                   ) -> JoinedObjects:
    """join_split_objects on fused's positions, then only the joined objects fused again
    from their views (fuse_objects); the others keep their rows (a refined position and
    its uncertainty stay). Arrays per detection (N,), positions (N, 2) metres."""
    if radius_m <= 0 or len(fused.east) < 2:
        return JoinedObjects(labels, fused, 0)
    pos = np.stack([fused.east, fused.north], axis=1)
    new = join_split_objects(labels, pos, fused.class_index, det_image, det_cam,
                             det_bearing_deg, radius_m)
    if np.array_equal(new, labels):
        return JoinedObjects(labels, fused, 0)
    has = new >= 0
    n_new = int(new.max()) + 1 if has.any() else 0
    n_old = len(fused.east)
    old = np.maximum(labels, 0)
    lowest = np.full(n_new, n_old)
    highest = np.full(n_new, -1)
    np.minimum.at(lowest, new[has], old[has])
    np.maximum.at(highest, new[has], old[has])
    size_new = np.bincount(new[has], minlength=n_new)
    size_old = np.bincount(labels[labels >= 0], minlength=n_old)
    lowest = np.minimum(lowest, n_old - 1)
    same = (lowest == highest) & (size_new == size_old[lowest])  # an old object, whole
    out = fused.take(lowest)
    changed = np.flatnonzero(~same)
    rows = np.flatnonzero(has & ~same[np.maximum(new, 0)])
    part = fuse_objects(np.searchsorted(changed, new[rows]), det_pos[rows], det_cam[rows],
                        det_bearing_deg[rows], det_score[rows], det_class[rows],
                        det_image[rows])
    for f in fields(part):
        if getattr(part, f.name) is not None:
            getattr(out, f.name)[changed] = getattr(part, f.name)
    return JoinedObjects(new, out, int(np.sum((labels >= 0) & ~has)))
