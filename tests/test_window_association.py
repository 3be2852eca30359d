"""Window association: windows, edge aggregation, sparse cannot-link clustering, tiles."""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from geograph_cli.clustering.sparse import (
    sparse_cannot_link,
    sparse_connected_components,
)
from geograph_cli.mapping.global_association import (
    CameraSet,
    WindowOptions,
    associate_map,
    labels_from_objects,
)
from geograph_cli.mapping.tiles import make_tiles, owning_tile
from geograph_cli.mapping.windows import (
    EdgeRecords,
    aggregate_edges,
    camera_pair_windows,
    camera_windows,
    cap_window,
)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-100, 100), st.floats(-100, 100)), min_size=1,
                max_size=40), st.floats(1.0, 60.0))
def test_windows_cover_every_camera_pair_within_the_radius(points, radius):
    pos = np.array(points, dtype=float)
    windows = camera_windows(pos, radius)
    covered = set()
    for w in windows:
        covered.update(itertools.combinations(sorted(w.tolist()), 2))
    for a, b in itertools.combinations(range(len(pos)), 2):
        if np.linalg.norm(pos[a] - pos[b]) <= radius:
            assert (a, b) in covered
    for w in windows:  # and nothing farther than the radius from its seed
        assert np.all(np.linalg.norm(pos[w] - pos[w[0]], axis=1) <= radius + 1e-9)


def test_windows_are_unique_and_seed_first_nearest_next():
    pos = np.array([[0.0, 0.0], [5.0, 0.0], [12.0, 0.0], [100.0, 0.0]])
    windows = camera_windows(pos, 10.0)
    assert [w.tolist() for w in windows] == [[0, 1], [1, 0, 2], [2, 1], [3]]
    # A second camera at the same place as camera 3 has the same window: kept once.
    windows = camera_windows(np.vstack([pos, [[100.0, 0.0]]]), 10.0)
    assert [w.tolist() for w in windows][-1] == [3, 4]
    assert len({tuple(sorted(w.tolist())) for w in windows}) == len(windows)


def test_back_to_back_pinholes_do_not_share_a_window():
    pos = np.array([[0.0, 0.0], [3.0, 0.0]])
    windows = camera_windows(pos, 10.0, pinhole=np.array([True, True]),
                             heading_deg=np.array([0.0, 180.0]))
    assert all(len(w) == 1 for w in windows)


def test_cap_window_keeps_the_seed_and_nearest_cameras_within_the_node_budget():
    w = np.array([4, 2, 7, 1])
    counts = np.zeros(8, int)
    counts[[4, 2, 7, 1]] = [100, 100, 100, 100]
    assert cap_window(w, counts, 256).tolist() == [4, 2]
    assert cap_window(w, counts, 50).tolist() == [4]


def test_mean_aggregation_counts_windows_that_scored_a_pair_under_the_floor_as_zero():
    det_image = np.array([0, 1])
    windows = [np.array([0, 1]), np.array([1, 0]), np.array([0, 1, 2])]
    keys, counts = camera_pair_windows(windows, 3)
    # The pair was kept by two of the three windows holding both cameras.
    records = EdgeRecords(np.array([0, 0]), np.array([1, 1]), np.array([0.9, 0.6]))
    mean = aggregate_edges(records, det_image, keys, counts, 3, "mean")
    assert np.isclose(mean.p[0], 1.5 / 3)
    top = aggregate_edges(records, det_image, keys, counts, 3, "max")
    assert np.isclose(top.p[0], 0.9)


def _random_scores(rng, n_images, per_image):
    image = np.repeat(np.arange(n_images), per_image)
    n = len(image)
    p = rng.random((n, n))
    return image, (p + p.T) / 2


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_sparse_cannot_link_never_puts_two_detections_of_one_image_together(seed):
    rng = np.random.default_rng(seed)
    image, p = _random_scores(rng, 4, 3)
    a, b = np.triu_indices(len(image), 1)
    labels = sparse_cannot_link(len(image), a, b, p[a, b], image, 0.3)
    for k in np.unique(labels):
        members = image[labels == k]
        assert len(members) == len(np.unique(members))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_sparse_cannot_link_does_not_depend_on_the_order_of_the_edges(seed):
    rng = np.random.default_rng(seed)
    image, p = _random_scores(rng, 4, 3)
    a, b = np.triu_indices(len(image), 1)
    keep = rng.random(len(a)) < 0.6
    a, b, w = a[keep], b[keep], p[a, b][keep]
    first = sparse_cannot_link(len(image), a, b, w, image, 0.5)
    perm = rng.permutation(len(a))
    second = sparse_cannot_link(len(image), b[perm], a[perm], w[perm], image, 0.5)
    assert np.array_equal(first, second)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_sparse_cannot_link_clusters_disjoint_graphs_as_each_alone(seed):
    # Components are merged one at a time: two graphs side by side (no pair between them)
    # give each graph's own clustering, whatever order their detections are numbered in.
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(3):
        image, p = _random_scores(rng, int(rng.integers(2, 5)), int(rng.integers(1, 4)))
        a, b = np.triu_indices(len(image), 1)
        keep = rng.random(len(a)) < 0.7
        parts.append((image, a[keep], b[keep], p[a, b][keep]))
    alone = [sparse_cannot_link(len(im), a, b, w, im, 0.5) for im, a, b, w in parts]
    sizes = [len(im) for im, *_ in parts]
    start = np.cumsum([0] + sizes[:-1])
    # Interleave the detections of the three graphs in one numbering.
    order = rng.permutation(sum(sizes))
    where = np.empty_like(order)
    where[order] = np.arange(len(order))
    image = np.empty(len(order), np.int64)
    i, j, w = [], [], []
    for k, (im, a, b, p) in enumerate(parts):
        ids = where[start[k] + np.arange(len(im))]
        image[ids] = im + 100 * k
        i.append(ids[a])
        j.append(ids[b])
        w.append(p)
    together = sparse_cannot_link(len(image), np.concatenate(i), np.concatenate(j),
                                  np.concatenate(w), image, 0.5)
    for k, labels in enumerate(alone):
        ids = where[start[k] + np.arange(sizes[k])]
        assert _same_partition(together[ids], labels)
    assert len(np.unique(together)) == sum(len(np.unique(labels)) for labels in alone)


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    pairs = set(zip(a.tolist(), b.tolist(), strict=True))
    return len(pairs) == len(set(a.tolist())) == len(set(b.tolist()))


def test_sparse_cannot_link_refuses_the_chain_that_connected_components_make():
    # Two trees seen from images 0 and 1; one wrong edge (0a-1b) links them in cc.
    image = np.array([0, 0, 1, 1])
    i = np.array([0, 1, 0])
    j = np.array([2, 3, 3])
    p = np.array([0.9, 0.9, 0.6])
    assert sparse_cannot_link(4, i, j, p, image).tolist() == [0, 1, 0, 1]
    assert len(np.unique(sparse_connected_components(4, i, j, p))) == 1


def test_sparse_cannot_link_uses_the_mean_of_all_scored_pairs_between_clusters():
    # a(img0) and b(img1) link strongly; c(img2) links to a at 0.7 but to b at 0.1:
    # the mean 0.4 < 0.5 keeps c apart.
    image = np.array([0, 1, 2])
    labels = sparse_cannot_link(3, np.array([0, 0, 1]), np.array([1, 2, 2]),
                                np.array([0.95, 0.7, 0.1]), image)
    assert labels.tolist() == [0, 0, 1]


def _street(n_cams=24, spacing=10.0, trees_every=8.0, seed=0):
    rng = np.random.default_rng(seed)
    cam = np.stack([np.arange(n_cams) * spacing, np.zeros(n_cams)], axis=1)
    trees = np.stack([np.arange(-10, n_cams * spacing + 10, trees_every),
                      np.full(int(np.ceil((n_cams * spacing + 20) / trees_every)), 8.0)],
                     axis=1)
    det_image, det_tree = [], []
    for c in range(n_cams):
        near = np.flatnonzero(np.linalg.norm(trees - cam[c], axis=1) < 30.0)
        det_image.extend([c] * len(near))
        det_tree.extend(near.tolist())
    det_image, det_tree = np.array(det_image), np.array(det_tree)
    det_pos = trees[det_tree] + rng.normal(0, 1.0, (len(det_tree), 2))
    return cam, det_image, det_tree, det_pos


def _truth_scorer(det_tree):
    def score(windows):
        return [np.where(det_tree[w][:, None] == det_tree[w][None, :], 0.9, 0.05)
                for w in windows]
    return score


def test_window_association_finds_each_tree_once_along_a_street():
    cam, det_image, det_tree, det_pos = _street()
    cams = CameraSet(cam, np.zeros(len(cam)), np.zeros(len(cam), bool))
    objects = associate_map(cams, det_image, np.ones(len(det_image)), det_pos,
                            _truth_scorer(det_tree), options=WindowOptions(radius_m=30.0))
    labels = labels_from_objects(objects, len(det_image))
    # Every tree is one object, though it is seen from cameras 50 m apart (more than the
    # window radius): windows overlap, so the pairs chain.
    for t in np.unique(det_tree):
        assert len(np.unique(labels[det_tree == t])) == 1
    assert len(objects) == len(np.unique(det_tree))


def test_tiled_association_gives_the_same_objects_as_one_piece():
    cam, det_image, det_tree, det_pos = _street(n_cams=40, seed=3)
    rng = np.random.default_rng(1)
    cam = cam + rng.normal(0, 0.5, cam.shape) + [5.0, 50.0]
    det_pos = det_pos + [5.0, 50.0]
    cams = CameraSet(cam, np.zeros(len(cam)), np.zeros(len(cam), bool))
    # A noisy scorer, so the clustering has real decisions to make.
    noise = rng.random((len(det_image), len(det_image)))
    noise = (noise + noise.T) / 2

    def score(windows):
        return [np.clip(np.where(det_tree[w][:, None] == det_tree[w][None, :], 0.7, 0.2)
                        + 0.4 * (noise[np.ix_(w, w)] - 0.5), 0, 1) for w in windows]

    one = associate_map(cams, det_image, np.ones(len(det_image)), det_pos, score)
    tiled = associate_map(cams, det_image, np.ones(len(det_image)), det_pos, score,
                          options=WindowOptions(tile_size_m=100.0))
    assert len(make_tiles(cam, 100.0, 100.0)) == 4
    assert sorted(map(tuple, map(sorted, one))) == sorted(map(tuple, map(sorted, tiled)))


def test_every_position_has_exactly_one_owning_tile():
    rng = np.random.default_rng(0)
    cam = rng.uniform(0, 300, (50, 2))
    tiles = make_tiles(cam, 100.0, 50.0)
    pos = rng.uniform(-50, 350, (200, 2))
    owner = owning_tile(tiles, pos)
    assert (owner >= 0).all()
    for k, t in enumerate(owner):
        if any(tile.holds(pos[k:k + 1])[0] for tile in tiles):
            assert tiles[t].holds(pos[k:k + 1])[0]
