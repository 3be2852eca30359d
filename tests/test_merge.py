"""City-scale merging of overlapping scenes and the fusion of an object's views."""

from __future__ import annotations

import numpy as np
import pytest

from geograph_cli.mapping.merge import fuse_objects, merge_scene_objects, view_covariance


def _street(n_cams: int = 12, spacing: float = 10.0, rng_seed: int = 0):
    """Cameras along a street, a tree every 7 m at 6 m from the road; detections per view."""
    rng = np.random.default_rng(rng_seed)
    cams = np.stack([np.arange(n_cams) * spacing, np.zeros(n_cams)], axis=1)
    trees = np.stack([np.arange(0, n_cams * spacing, 7.0),
                      np.full(int(np.ceil(n_cams * spacing / 7.0)), 6.0)], axis=1)
    det_image, det_tree, det_pos, det_cam, det_bearing = [], [], [], [], []
    for c, cam in enumerate(cams):
        for t, tree in enumerate(trees):
            if np.linalg.norm(tree - cam) < 18.0:
                det_image.append(c)
                det_tree.append(t)
                det_cam.append(cam)
                d = tree - cam
                det_bearing.append(np.degrees(np.arctan2(d[0], d[1])) + rng.normal(0, 0.5))
                det_pos.append(tree + rng.normal(0, 0.4, 2))
    return (cams, trees, np.array(det_image), np.array(det_tree), np.array(det_pos),
            np.array(det_cam), np.array(det_bearing))


def _scene_groups(det_image, det_tree, n_cams, views=4):
    """Overlapping scenes of `views` consecutive cameras; each scene groups detections by tree."""
    groups = []
    for start in range(0, n_cams - views + 1):
        in_scene = np.isin(det_image, np.arange(start, start + views))
        for t in np.unique(det_tree[in_scene]):
            groups.append(np.flatnonzero(in_scene & (det_tree == t)))
    return groups


def test_overlapping_scenes_merge_to_the_true_object_count() -> None:
    cams, trees, det_image, det_tree, det_pos, det_cam, _ = _street()
    groups = _scene_groups(det_image, det_tree, len(cams))
    labels = merge_scene_objects(groups, np.ones(len(groups)), det_image,
                                 np.zeros(len(det_image), int), det_pos, merge_radius_m=1.0)
    seen = np.unique(det_tree)
    assert labels.max() + 1 == len(seen)
    # Every object holds exactly one tree's detections.
    for k in range(labels.max() + 1):
        assert len(np.unique(det_tree[labels == k])) == 1


def test_shared_detection_does_not_join_two_detections_of_one_image() -> None:
    # Detections 0 and 1 are in image 0, detection 2 in image 1.
    det_image = np.array([0, 0, 1])
    groups = [np.array([0, 2]), np.array([1, 2])]
    pos = np.array([[0.0, 0.0], [0.5, 0.0], [0.2, 0.0]])
    labels = merge_scene_objects(groups, np.array([2.0, 1.0]), det_image, np.zeros(3, int), pos)
    assert labels[0] == labels[2] != labels[1]


def test_distance_merge_respects_class_radius_and_cannot_link() -> None:
    det_image = np.array([0, 1, 2, 2])
    det_class = np.array([0, 0, 0, 1])
    pos = np.array([[0.0, 0.0], [0.8, 0.0], [5.0, 0.0], [0.4, 0.0]])
    groups = [np.array([0]), np.array([1]), np.array([2]), np.array([3])]
    labels = merge_scene_objects(groups, np.ones(4), det_image, det_class, pos, merge_radius_m=1.0)
    assert labels[0] == labels[1]  # same class, 0.8 m apart
    assert labels[2] != labels[0]  # too far
    assert labels[3] != labels[0]  # another class
    # Two detections of the same image never merge, however close.
    labels = merge_scene_objects([np.array([0]), np.array([1])], np.ones(2), np.array([0, 0]),
                                 np.zeros(2, int), np.array([[0.0, 0.0], [0.1, 0.0]]))
    assert labels[0] != labels[1]


def test_ungrouped_detections_get_no_object() -> None:
    labels = merge_scene_objects([np.array([1])], np.ones(1), np.array([0, 1]), np.zeros(2, int),
                                 np.zeros((2, 2)))
    assert labels.tolist() == [-1, 0]


def test_fusion_beats_per_view_mean_and_reports_honest_uncertainty() -> None:
    cams, trees, det_image, det_tree, det_pos, det_cam, det_bearing = _street(rng_seed=1)
    fused = fuse_objects(det_tree, det_pos, det_cam, det_bearing, np.ones(len(det_tree)),
                         np.zeros(len(det_tree), int), det_image, range_sigma_frac=0.05,
                         bearing_sigma_deg=0.5)
    seen = np.unique(det_tree)
    err_fused = np.hypot(fused.east[seen] - trees[seen, 0], fused.north[seen] - trees[seen, 1])
    mean_pos = np.array([det_pos[det_tree == t].mean(axis=0) for t in seen])
    err_mean = np.linalg.norm(mean_pos - trees[seen], axis=1)
    assert np.mean(err_fused) <= np.mean(err_mean) * 1.05
    multi = seen[fused.n_views[seen] >= 2]
    assert len(multi) >= len(seen) - 2
    assert fused.triangulated[multi].all() and not fused.triangulated[fused.n_views == 1].any()
    assert np.all(fused.uncertainty_m[seen] > 0) and np.all(fused.uncertainty_m[multi] < 2.0)
    # More views, less uncertainty.
    single = fused.n_views == 1
    if single.any():
        assert fused.uncertainty_m[single].min() > np.median(fused.uncertainty_m[multi])


def test_view_covariance_axes() -> None:
    cov = view_covariance(np.array([[0.0, 0.0]]), np.array([[0.0, 10.0]]), 0.1, 1.0)[0]
    # The ray points north: range error (1 m) along north, bearing error across (east).
    assert cov[1, 1] == pytest.approx(1.0)
    assert cov[0, 0] == pytest.approx((np.radians(1.0) * 10) ** 2)
    assert cov[0, 1] == pytest.approx(0.0, abs=1e-12)
