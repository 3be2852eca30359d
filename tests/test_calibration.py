"""Platt calibration of edge probabilities: known answers, composition, the model's use."""

from __future__ import annotations

import numpy as np
import torch
from scipy.special import expit

from geograph_cli.metrics.reid import scene_edges
from geograph_cli.model.config import DetectorConfig
from geograph_cli.model.geograph import GeoGraphConfig, GeoGraphModel
from geograph_cli.training.calibration import (
    PlattFit,
    calibrated_config,
    fit_platt,
    fit_scene_edges,
    probability_logit,
)


def test_fit_recovers_the_scale_and_bias_that_made_the_labels() -> None:
    rng = np.random.default_rng(0)
    z = rng.normal(0.0, 2.0, 20000)
    same = rng.random(z.size) < expit(0.5 * z - 1.5)  # over-confident, biased high
    fit = fit_platt(expit(z), same)
    assert abs(fit.scale - 0.5) < 0.05 and abs(fit.bias + 1.5) < 0.1
    assert fit.n_pairs == z.size and fit.n_same == int(same.sum())


def test_calibrated_probabilities_are_calibrated() -> None:
    rng = np.random.default_rng(1)
    p = rng.random(20000)
    same = rng.random(p.size) < p ** 3  # raw scores far too high
    fit = fit_platt(p, same)
    q = fit.apply(p)
    for lo, hi in ((0.0, 0.2), (0.2, 0.5), (0.5, 1.0)):
        inside = (q >= lo) & (q < hi)
        assert abs(same[inside].mean() - q[inside].mean()) < 0.03


def test_too_few_pairs_of_either_kind_leave_the_scores_alone() -> None:
    fit = fit_platt(np.full(100, 0.9), np.zeros(100, dtype=bool))
    assert (fit.scale, fit.bias) == (1.0, 0.0)
    assert fit_scene_edges([]) == PlattFit(1.0, 0.0, 0, 0)
    assert np.allclose(fit.apply(np.array([0.2, 0.7])), [0.2, 0.7])


def test_composed_config_equals_applying_the_fit_to_its_probabilities() -> None:
    base = GeoGraphConfig(detector=DetectorConfig(num_classes=1), edge_logit_scale=0.7,
                          edge_logit_bias=0.4)
    fit = PlattFit(1.8, -0.9, 100, 50)
    composed = calibrated_config(base, fit)
    logits = torch.linspace(-6, 6, 25)
    before = torch.sigmoid(base.edge_logit_scale * logits + base.edge_logit_bias).numpy()
    model = GeoGraphModel(composed)
    after = model.edge_probabilities(logits).numpy()
    assert np.allclose(after, fit.apply(before), atol=1e-5)


def test_logit_stays_finite_for_saturated_scores() -> None:
    assert np.isfinite(probability_logit(np.array([0.0, 1.0]))).all()


def test_fit_on_scene_edges_uses_cross_view_pairs_and_truth() -> None:
    rng = np.random.default_rng(2)
    edges = []
    for _ in range(40):
        obj = np.repeat(np.arange(4), 2)  # 4 objects seen in views 0 and 1
        view = np.tile([0, 1], 4)
        same = obj[:, None] == obj[None, :]
        scores = np.where(same, 0.95, rng.uniform(0.4, 0.9, same.shape))  # negatives high
        edges.append(scene_edges((scores + scores.T) / 2, obj, view))
    fit = fit_scene_edges(edges)
    assert fit.n_same == 40 * 4
    calibrated = fit.apply(np.array([0.6, 0.95]))
    assert calibrated[0] < 0.3 and calibrated[1] > 0.5
