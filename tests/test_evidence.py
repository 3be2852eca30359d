"""Object evidence: expected views, ray residuals and the evidence score."""

from __future__ import annotations

import numpy as np

from geograph_cli.mapping.evidence import (
    evidence_score,
    expected_views,
    ray_residuals_m,
    views_per_object,
    visible_range_m,
)


def test_expected_views_counts_cameras_in_range_and_in_the_field_of_view():
    cams = np.array([[0.0, 0.0], [10.0, 0.0], [50.0, 0.0], [0.0, -10.0]])
    heading = np.array([0.0, 0.0, 0.0, 180.0])
    hfov = np.array([360.0, 360.0, 360.0, 90.0])
    obj = np.array([[0.0, 10.0]])
    # Cameras 0 and 1 (panoramas within 30 m); 2 is too far; 3 looks away (south).
    assert expected_views(obj, cams, heading, hfov, 30.0).tolist() == [2]
    heading[3] = 0.0  # now it looks north, at the object
    assert expected_views(obj, cams, heading, hfov, 30.0).tolist() == [3]
    # At the edge of the field of view (45 deg off a 90 deg camera) it is not expected.
    assert expected_views(np.array([[10.0, 0.0]]), cams[3:], heading[3:], hfov[3:],
                          30.0).tolist() == [0]


def test_object_seen_by_one_of_six_expected_cameras_scores_below_one_seen_by_five():
    one = evidence_score(np.array([0.8]), np.array([1]), np.array([6]), np.array([0.0]))
    five = evidence_score(np.array([0.8]), np.array([5]), np.array([6]), np.array([0.0]))
    assert one[0] < five[0]
    assert np.isclose(five[0], 0.8 * np.sqrt(5 / 6))


def test_rays_that_disagree_cost_score():
    good = evidence_score(np.array([0.8]), np.array([4]), np.array([4]), np.array([1.0]))
    bad = evidence_score(np.array([0.8]), np.array([4]), np.array([4]), np.array([6.0]))
    assert np.isclose(good[0], 0.8)
    assert bad[0] < 0.05


def test_ray_residual_is_the_distance_from_the_object_to_its_rays():
    cams = np.array([[0.0, 0.0], [10.0, 0.0]])
    obj = np.array([[0.0, 10.0]])
    # Ray 0 points straight at the object; ray 1 points north from (10, 0): 10 m off.
    res = ray_residuals_m(np.array([0, 0]), cams, np.array([0.0, 0.0]), obj)
    assert np.isclose(res[0], np.sqrt((0 + 100) / 2))


def test_views_per_object_counts_distinct_images():
    labels = np.array([0, 0, 0, 1, -1])
    image = np.array([3, 3, 4, 4, 5])
    assert views_per_object(labels, image).tolist() == [2, 1]


def test_visible_range_comes_from_objects_seen_twice():
    labels = np.array([0, 0, 1])
    image = np.array([0, 1, 0])
    cam = np.array([[0.0, 0.0], [0.0, 20.0], [0.0, 0.0]])
    obj = np.array([[0.0, 10.0], [0.0, 90.0]])
    # Only object 0 (two images, 10 m from both) counts; object 1 (one view, 90 m) not.
    assert np.isclose(visible_range_m(labels, image, cam, obj, 0.9), 10.0)
