"""City-scale merging of overlapping scenes and the fusion of an object's views."""

from __future__ import annotations

import numpy as np
import pytest

from geograph_cli.mapping.merge import (
    fuse_objects,
    join_and_refit,
    join_split_objects,
    merge_scene_objects,
    view_covariance,
)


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


def _bearings(cams: np.ndarray, target: np.ndarray) -> np.ndarray:
    d = target - cams
    return np.degrees(np.arctan2(d[:, 0], d[:, 1]))


TREE, OTHER = np.array([0.0, 6.0]), np.array([8.0, 6.0])
# Cameras 0-5 see both trees; association gave the tree's views from cameras 0-2 object 1
# and from 3-5 object 2; the other tree (object 0) is whole.
SPLIT_LABELS = np.array([1, 1, 1, 2, 2, 2, 0, 0, 0, 0, 0, 0])


def _split_street() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(det_cam (12, 2) m, det_image (12,), det_bearing (12,) deg): six cameras 4 m apart
    along y = 0, each seeing TREE then (rows 6-11) OTHER."""
    cams = np.stack([np.arange(6) * 4.0 - 10.0, np.zeros(6)], axis=1)
    det_bearing = np.concatenate([_bearings(cams, TREE), _bearings(cams, OTHER)])
    return np.concatenate([cams, cams]), np.concatenate([np.arange(6), np.arange(6)]), det_bearing


def test_join_makes_one_object_of_a_tree_split_between_two_runs_of_cameras() -> None:
    # The split halves lie 0.8 m apart; the other tree is 8 m on.
    det_cam, det_image, det_bearing = _split_street()
    labels = SPLIT_LABELS
    obj_pos = np.array([OTHER, TREE + [-0.4, 0.0], TREE + [0.4, 0.0]])
    out = join_split_objects(labels, obj_pos, np.zeros(3, int), det_image, det_cam,
                             det_bearing, 2.0)
    assert np.array_equal(out, [1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0])
    # Off, or farther apart than the radius, nothing changes.
    for radius in (0.0, 0.5):
        assert np.array_equal(join_split_objects(labels, obj_pos, np.zeros(3, int), det_image,
                                                 det_cam, det_bearing, radius), labels)
    # Objects of two classes are never one.
    assert np.array_equal(join_split_objects(labels, obj_pos, np.array([0, 0, 1]), det_image,
                                             det_cam, det_bearing, 2.0), labels)


def test_join_keeps_the_better_detection_of_an_image_both_parts_saw() -> None:
    # Both parts hold a detection of image 2: the one pointing at the tree stays, the
    # other (a box on something 3 m to the side) leaves.
    cams = np.stack([np.arange(5) * 4.0 - 8.0, np.zeros(5)], axis=1)
    tree = np.array([0.0, 7.0])
    det_image = np.array([0, 1, 2, 2, 3, 4])
    det_cam = cams[det_image]
    det_bearing = _bearings(det_cam, tree)
    det_bearing[3] = _bearings(cams[2:3], tree + [3.0, 0.0])[0]
    labels = np.array([0, 0, 0, 1, 1, 1])
    obj_pos = np.array([tree + [0.0, -0.5], tree + [0.0, 0.5]])
    out = join_split_objects(labels, obj_pos, np.zeros(2, int), det_image, det_cam,
                             det_bearing, 2.0)
    assert np.array_equal(out, [0, 0, 0, -1, 0, 0])
    # Cannot-link holds in the joined object: one detection per image.
    kept = out >= 0
    assert len(np.unique(det_image[kept])) == kept.sum()


def test_join_leaves_two_things_seen_together_apart() -> None:
    # Two signs on one pole, 0.6 m apart, both seen in every one of four images: two
    # objects, however close.
    cams = np.stack([np.arange(4) * 5.0 - 7.5, np.zeros(4)], axis=1)
    a, b = np.array([0.0, 5.0]), np.array([0.6, 5.0])
    det_image = np.concatenate([np.arange(4), np.arange(4)])
    det_cam = cams[det_image]
    det_bearing = np.concatenate([_bearings(cams, a), _bearings(cams, b)])
    labels = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    out = join_split_objects(labels, np.stack([a, b]), np.zeros(2, int), det_image, det_cam,
                             det_bearing, 2.0)
    assert np.array_equal(out, labels)


def test_join_judges_groups_not_pairs() -> None:
    # A and C are two things seen together in all their images; B, between them and seen
    # apart from both, joins one of them, and A and C still never become one object.
    cams = np.stack([np.arange(8) * 3.0, np.zeros(8)], axis=1)
    pos = np.array([[0.0, 6.0], [0.9, 6.0], [1.8, 6.0]])
    det_image = np.array([0, 1, 2, 3, 4, 5, 0, 1, 2, 3])
    labels = np.array([0, 0, 0, 0, 1, 1, 2, 2, 2, 2])
    det_cam = cams[det_image]
    det_bearing = _bearings(det_cam, pos[labels])
    out = join_split_objects(labels, pos, np.zeros(3, int), det_image, det_cam, det_bearing,
                             2.0)
    assert out.max() == 1  # B joined one of them
    assert out[0] != out[6]  # A and C stay apart
    for k in range(out.max() + 1):
        imgs = det_image[out == k]
        assert len(np.unique(imgs)) == len(imgs)


def test_join_and_refit_keeps_the_rows_of_objects_it_did_not_join() -> None:
    det_cam, det_image, det_bearing = _split_street()
    det_pos = np.concatenate([np.tile(TREE, (6, 1)), np.tile(OTHER, (6, 1))])
    labels = SPLIT_LABELS
    score = np.full(12, 0.8)
    fused = fuse_objects(labels, det_pos, det_cam, det_bearing, score, np.zeros(12, int),
                         det_image)
    # Refinement placed the whole tree 0.1 m off its views; the join must not undo that.
    fused.east[0] += 0.1
    fused.uncertainty_m[0] = 0.123
    fused.east[1] -= 0.4
    fused.east[2] += 0.4
    out = join_and_refit(labels, fused, det_pos, det_cam, det_bearing, score,
                         np.zeros(12, int), det_image, 2.0)
    assert out.released == 0 and len(out.fused.east) == 2
    assert out.fused.east[0] == fused.east[0] and out.fused.uncertainty_m[0] == 0.123
    assert out.fused.n_views[1] == 6
    assert np.hypot(out.fused.east[1] - TREE[0], out.fused.north[1] - TREE[1]) < 0.05
    # Nothing within the radius: the same labels and objects come back.
    same = join_and_refit(labels, fused, det_pos, det_cam, det_bearing, score,
                          np.zeros(12, int), det_image, 0.3)
    assert same.labels is labels and same.fused is fused
